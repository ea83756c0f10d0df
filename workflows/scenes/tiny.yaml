# A 6x2x2-voxel cantilever under gravity: the smallest end-to-end run (tests, smoke checks).
name: tiny
volume:
  phantom: block
  size: [6, 2, 2]
  spacing: [0.01, 0.01, 0.01]
materials:
  1: {name: rubber, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
loads:
  gravity: {acceleration: [0, 0, -9.81]}
solver:
  dt: 0.01
  steps: 4
  rayleigh: {alpha: 1.0, beta: 0.001}
  device: cpu
output:
  every: 2
