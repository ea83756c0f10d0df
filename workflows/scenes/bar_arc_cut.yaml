# The paper's Figure 13: an arc-shaped cut that crosses two sub-domains and their overlap. The heterogeneous
# bar of bar.yaml (soft 0-12 cm, stiff 12-14 cm, medium 14-20 cm along x), coupled through the EFG overlap,
# is cut from above by an edge across its width that swings on a 5 cm arc about an axis 6 cm above the bar's
# axis at x = 13 cm: from x = 10.5 cm in the soft part, through the stiff section, to 15.5 cm in the medium
# one, 1 cm deep at the bottom of its swing. The overlap's material distances go around the crack.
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
    edge: [[0, -0.01, -0.05], [0, 0.03, -0.05]]   # the edge 5 cm below the blade frame's origin (the arc's centre)
    keyframes:
      - {time: 0.05, position: [0.13, 0.0, 0.06], rotation_deg: [0, -30, 0]}
      - {time: 0.25, position: [0.13, 0.0, 0.06], rotation_deg: [0, 30, 0]}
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
