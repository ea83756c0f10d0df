# The paper's Figure 13: an arc-shaped cut that crosses two sub-domains and their overlap. The heterogeneous
# bar of bar.yaml (20 cm x 2 cm x 2 cm: soft 0-12 cm, stiff 12-14 cm, medium 14-20 cm along x), coupled through
# the EFG overlap, is cut by an upright scalpel (tip 1.25 cm under the top face) drawn on an arc of 8 cm radius
# about a vertical axis 7 cm off the bar's y-min side at x = 13 cm: it enters that side at x = 8.6 cm in the soft
# part, bows 1 cm into the bar's width through the stiff section and leaves the same side at 17.4 cm in the medium
# one. The crack runs through pure FE elements on both sides of the overlap and frees nothing; the overlap's
# material distances go around it.
name: bar_arc_cut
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
blades:
  - name: arc
    edge: [[0, 0.08, 0.005], [0, 0.08, 0.03]]   # upright, 8 cm from the blade frame's origin (the arc's centre)
    keyframes:
      - {time: 0.05, position: [0.13, -0.07, 0.0], rotation_deg: [0, 0, 35]}
      - {time: 0.25, position: [0.13, -0.07, 0.0], rotation_deg: [0, 0, -35]}
solver:
  dt: 0.01
  steps: 40
  rayleigh: {alpha: 1.0, beta: 0.001}
  coupling: hybrid
  coupling_iterations: 20
  corotational: false
  precision: float64
  tolerance: 1.0e-8
output:
  every: 5
