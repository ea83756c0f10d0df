# a point force as text with a unit ('10 N'); must fail: loads.point[0].force: must be a list of 3 numbers, got '10 N'
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
loads:
  point:
    - {at: [0, 0, 0], force: '10 N'}
