# The paper's Figure 11: the steak of steak.yaml (bone 9e8 Pa, muscle and fat 3e7 Pa) cut across its width
# through bone and muscle while it is pressed from above. A scalpel, held upright with its tip 2 cm deep, is
# drawn along y at x = 8.2 cm (between two voxel columns) in 0.15 s; the cut faces are separated as it goes.
name: steak_cut
volume:
  phantom: steak
  size: [40, 28, 8]          # voxels
  spacing: [0.004, 0.004, 0.004]   # 4 mm voxels: a 16 cm x 11 cm x 3.2 cm steak
materials:
  1: {name: bone,   E: 9.0e8, nu: 0.333, density: 1900.0}
  2: {name: muscle, E: 3.0e7, nu: 0.333, density: 1060.0}
  3: {name: fat,    E: 3.0e7, nu: 0.333, density: 920.0}
void_labels: [0]
boundary:
  fixed:
    - {face: zmin, components: [z]}            # rests on the table
    - {box: [[-1, -1, -1], [0.02, 1, 1]]}      # one end clamped
loads:
  gravity: {acceleration: [0, 0, -9.81]}
  traction:
    - {box: [[0.09, -1, 0.029], [1, 1, 1]], value: [0, 0, -1.0e5], curve: {ramp: 0.1}}   # a press on the top
blades:
  - name: scalpel
    length: 0.04               # the tip lowest, 2 cm under the top face, the rest above the steak
    keyframes:
      - {time: 0.0, position: [0.082, -0.01, 0.01]}
      - {time: 0.15, position: [0.082, 0.125, 0.01]}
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
