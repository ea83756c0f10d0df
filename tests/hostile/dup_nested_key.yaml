# a key repeated inside a section (solver.dt twice); must fail: solver.dt: duplicate key 'dt' at lines 10 and 12
name: dup_nested_key
volume: {phantom: block, spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver:
  dt: 0.01
  steps: 2
  dt: 0.02
