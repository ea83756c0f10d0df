# a 0-byte .npy; must fail: vol.npy: volume.path: the file is empty (0 bytes)
# setup: file vol.npy empty
# stage: preprocess
name: X
volume: {path: vol.npy, spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
