# The paper's heterogeneous bar (bar.yaml: soft, stiff and medium along x, 6:1:3) clamped at one end and cut
# through in its soft part: a horizontal edge across the bar comes down at x = 10.25 cm (between two voxel
# columns) from t = 0.1 to 0.2 s, and the free end falls away under gravity.
name: bar_cut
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
  - name: cleaver
    edge: [[0, -0.01, 0], [0, 0.03, 0]]     # across the 2 cm width, and more
    keyframes:
      - {time: 0.1, position: [0.1025, 0.0, 0.03]}
      - {time: 0.2, position: [0.1025, 0.0, -0.02]}
solver:
  dt: 0.01
  steps: 40
  rayleigh: {alpha: 0.0, beta: 0.001}      # no mass damping: the free end falls freely
  corotational: true
  precision: float32
output:
  every: 5
