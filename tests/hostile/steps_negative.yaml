# steps: -5; must fail: solver.steps: must be >= 1, got -5
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: -5, device: cpu}
output: {png: false, vtu: false}
