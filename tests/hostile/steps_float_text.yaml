# steps: 1.0e12 (YAML 1.1 reads it as text: no sign in the exponent); must fail: solver.steps: must be an integer, got '1.0e12'
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 1.0e12, device: cpu}
output: {png: false, vtu: false}
