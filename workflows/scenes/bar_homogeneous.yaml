# The homogeneous bar of the paper's Figure 4: bar.yaml's geometry, load and solver, all of it the
# medium material. One sub-domain: `coupling: hybrid` builds no meshless layer here (nothing to couple).
name: bar_homogeneous
volume:
  phantom: block
  size: [40, 4, 4]
  spacing: [0.005, 0.005, 0.005]
materials:
  1: {name: medium, E: 5.0e7, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
loads:
  gravity: {acceleration: [0, 0, -9.81]}
solver:
  dt: 0.01
  steps: 60
  rayleigh: {alpha: 1.0, beta: 0.001}
  coupling: hybrid
  # small strain: under co-rotation the coupling's interface memory goes stale; one correction per
  # step then lets 8-53% errors through, converging costs 5-9x (benchmarks/RESULTS.md, "Hybrid
  # FEM/EFG coupling"); this load bends it by < 4% of its length
  corotational: false
  precision: float64
  tolerance: 1.0e-8
output:
  every: 10
