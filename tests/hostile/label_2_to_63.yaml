# a material label 2^63 (beyond int64, and beyond the int32 voxels); must fail: materials.9223372036854775808: label 9223372036854775808 is out of range for a voxel value (labels are int32
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
  9223372036854775808: {name: b, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
