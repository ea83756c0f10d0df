# a volume path holding a NUL character (os.stat raises ValueError: embedded null byte); must fail: volume.path: path contains a NUL character
name: nul_volume_path
volume: {path: "vol\0.nrrd"}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
solver: {dt: 0.01, steps: 2, device: cpu}
