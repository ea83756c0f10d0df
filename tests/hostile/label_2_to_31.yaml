# a material label 2^31 (one beyond int32, what volumes hold); must fail: materials.2147483648: label 2147483648 is out of range for a voxel value (labels are int32: -2147483648 to 2147483647)
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
  2147483648: {name: b, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
