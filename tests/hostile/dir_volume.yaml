# a directory named .nrrd as the volume; must fail: vol_dir.nrrd: volume.path: is a directory, not a file
# setup: dir vol_dir.nrrd
name: dir_volume
volume: {path: vol_dir.nrrd}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
solver: {dt: 0.01, steps: 2, device: cpu}
