# an .h5 where labels is a group; must fail: vol.h5: labels: 'labels' is an HDF5 group, not a dataset
# setup: file vol.h5 h5-labels-group
# stage: preprocess
name: X
volume: {path: vol.h5}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
