# a FIFO named .nrrd as the volume (reading it would block for ever); must fail: vol.nrrd: volume.path: is not a regular file (a FIFO)
# setup: fifo vol.nrrd
name: fifo_volume
volume: {path: vol.nrrd}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
solver: {dt: 0.01, steps: 2, device: cpu}
