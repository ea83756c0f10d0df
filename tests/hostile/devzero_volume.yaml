# a symlink to /dev/zero named .nrrd as the volume (reading it fills memory); must fail: zero.nrrd: volume.path: is not a regular file (a character device, through a symlink to /dev/zero)
# setup: symlink zero.nrrd /dev/zero
name: devzero_volume
volume: {path: zero.nrrd}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
solver: {dt: 0.01, steps: 2, device: cpu}
