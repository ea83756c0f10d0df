# a .npy of label -1 (no material for it); must fail: materials: label -1 occurs in
# setup: file vol.npy npy-minus-one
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
