# an .h5 whose array is called data, not labels; must fail: vol.h5: labels: HDF5 file has no 'labels' dataset (it holds: data)
# setup: file vol.h5 h5-no-labels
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
