# an .h5 labels dataset of rank 5; must fail: vol.h5: labels: a label volume must be 3-D, got 5-D shape (2, 2, 2, 2, 2)
# setup: file vol.h5 h5-rank-5
# stage: preprocess
name: X
volume: {path: vol.h5, spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
