# a symlink loop as the volume (loop.nrrd -> loop2.nrrd -> loop.nrrd); must fail: loop.nrrd: volume.path: is a symlink loop
# setup: loop loop.nrrd loop2.nrrd
name: loop_volume
volume: {path: loop.nrrd}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
solver: {dt: 0.01, steps: 2, device: cpu}
