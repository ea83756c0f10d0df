# The steak of steak.yaml on a material-aware octree (issue 4): same voxels, fewer elements.
# The paper's Figure 11 steak (bone 9e8 Pa, muscle and fat 3e7 Pa, nu 0.333) pressed from above
# while its underside rests on a table; the built-in scene of `make demo`.
name: steak_octree
volume:
  phantom: steak
  size: [40, 28, 8]          # voxels
  spacing: [0.004, 0.004, 0.004]   # 4 mm voxels: a 16 cm x 11 cm x 3.2 cm steak
materials:
  1: {name: bone,   E: 9.0e8, nu: 0.333, density: 1900.0}
  2: {name: muscle, E: 3.0e7, nu: 0.333, density: 1060.0}
  3: {name: fat,    E: 3.0e7, nu: 0.333, density: 920.0}
void_labels: [0]
mesh:
  coarsen: 1
  max_level: 2                 # octree: leaves of 1, 2 and 4 voxels, finest at boundaries and interfaces
boundary:
  fixed:
    - {face: zmin, components: [z]}            # rests on the table
    - {box: [[-1, -1, -1], [0.02, 1, 1]]}      # one end clamped
loads:
  gravity: {acceleration: [0, 0, -9.81]}
  traction:
    - {box: [[0.09, -1, 0.029], [1, 1, 1]], value: [0, 0, -1.0e5], curve: {ramp: 0.1}}   # a press on the top
solver:
  analysis: dynamic
  corotational: true
  dt: 0.005
  steps: 40
  rayleigh: {alpha: 2.0, beta: 0.0005}
  precision: float32
  device: auto
output:
  every: 5
