# Static cantilever, linear elasticity, float64: the case the tests compare with scikit-fem and beam theory.
name: cantilever
volume:
  phantom: block
  size: [20, 4, 4]
  spacing: [0.01, 0.01, 0.01]
materials:
  1: {name: steel_like, E: 1.0e9, nu: 0.3, density: 7800.0}
boundary:
  fixed:
    - {face: xmin}
loads:
  traction:
    - {face: xmax, value: [0, 0, -1.0e4]}
solver:
  analysis: static
  corotational: false
  dt: 1.0
  steps: 1
  precision: float64
