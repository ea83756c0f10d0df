# a .npy of int64 labels 2^40 (beyond the int32 voxels); must fail: vol.npy: labels: label values exceed int32
# setup: file vol.npy npy-int64-big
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
