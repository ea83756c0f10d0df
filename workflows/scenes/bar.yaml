# The paper's heterogeneous bar (Figure 4): three materials along x in the ratio 6:1:3, clamped at
# one end and sagging under gravity; three sub-domains solved apart and coupled through the EFG
# overlap (Algorithm 1). Compare with bar_homogeneous.yaml (the same bar in one material).
name: bar
volume:
  phantom: bar
  size: [40, 4, 4]
  spacing: [0.005, 0.005, 0.005]
materials:
  1: {name: soft,   E: 1.0e7, nu: 0.3, density: 1000.0}
  2: {name: stiff,  E: 3.0e8, nu: 0.3, density: 1000.0}
  3: {name: medium, E: 5.0e7, nu: 0.3, density: 1000.0}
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
  coupling_iterations: 1             # Algorithm 1 as the paper runs it: one correction per step
  # small strain: under co-rotation the coupling's interface memory goes stale; one correction per
  # step then lets 8-53% errors through, converging costs 5-9x (benchmarks/RESULTS.md, "Hybrid
  # FEM/EFG coupling"); this load bends it by < 4% of its length
  corotational: false
  precision: float64
  tolerance: 1.0e-8
output:
  every: 10
