# steps: 1000000000000 (a run that never ends, its per-step records growing without bound); must fail: solver.steps: 1e+12 steps would need about 931.3 TiB for their per-step records
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 1000000000000, device: cpu}
output: {png: false, vtu: false}
