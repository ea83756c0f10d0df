# a volume path that does not exist; must fail: no_such_volume.nrrd: volume.path: file not found
name: missing_volume
volume: {path: no_such_volume.nrrd}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
solver: {dt: 0.01, steps: 2, device: cpu}
