# a box with a NaN corner; must fail: boundary.fixed[0].box: must be 3 finite numbers, got [nan, 0, 0]
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {box: [[.nan, 0, 0], [1, 1, 1]]}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
