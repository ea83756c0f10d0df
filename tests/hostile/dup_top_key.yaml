# a second solver: section (YAML would keep only the last, losing dt and device); must fail: solver: duplicate key 'solver' at lines 9 and 12
name: dup_top_key
volume: {phantom: block, spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver:
  dt: 0.01
  device: cpu
solver:
  steps: 2
