# a 0-byte .nrrd; must fail: vol.nrrd: volume.path: the file is empty (0 bytes)
# setup: file vol.nrrd empty
# stage: preprocess
name: X
volume: {path: vol.nrrd}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
