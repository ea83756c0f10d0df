# solver.device: tpu; must fail: solver.device: must be one of auto, cpu, cuda, got 'tpu'
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: tpu}
output: {png: false, vtu: false}
