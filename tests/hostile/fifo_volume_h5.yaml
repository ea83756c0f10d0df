# a FIFO named .h5 as the volume (reading it would block for ever); must fail: vol.h5: volume.path: is not a regular file (a FIFO)
# setup: fifo vol.h5
name: fifo_volume_h5
volume: {path: vol.h5}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
solver: {dt: 0.01, steps: 2, device: cpu}
