# Two coupled beams (Figure 10): E 8e8 and 6e8 Pa, nu 0.33, clamped at x = 0, end load at the tip;
# the two sub-domains are solved apart and coupled through the EFG overlap (Algorithm 1).
name: beams
volume:
  phantom: beams
  size: [32, 4, 4]
  spacing: [0.01, 0.01, 0.01]
materials:
  1: {name: beam_a, E: 8.0e8, nu: 0.33, density: 1200.0}
  2: {name: beam_b, E: 6.0e8, nu: 0.33, density: 1200.0}
boundary:
  fixed:
    - {face: xmin}
loads:
  traction:
    - {face: xmax, value: [0, 0, -2.0e5], curve: {ramp: 0.05}}
solver:
  dt: 0.0166666667
  steps: 30
  rayleigh: {alpha: 0.5, beta: 0.0005}
  coupling: hybrid
  coupling_iterations: 1             # Algorithm 1 as the paper runs it: one correction per step
  # small strain: under co-rotation the coupling's interface memory goes stale; one correction per
  # step then lets 8-53% errors through, converging costs 5-9x (benchmarks/RESULTS.md, "Hybrid
  # FEM/EFG coupling"); this load bends it by < 4% of its length
  corotational: false
  precision: float64
  tolerance: 1.0e-8
output:
  every: 5
