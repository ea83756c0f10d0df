# bar_cut.yaml's bar and cleaver, with the cleaver off the voxel faces (at x = 10.13 cm; the voxel faces there lie
# at 9.75 and 10.25 cm) and the cut made on a lattice a quarter voxel apart: cutting.refine_below_voxel: 2 splits
# the voxels along the cleaver's path 4 x 4 x 4 when meshing, and the crack lies on the quarter-voxel face nearest
# the blade (x = 10.125 cm) instead of the voxel face 1.2 mm away.
name: bar_cut_fine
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
cutting:
  refine_below_voxel: 2
blades:
  - name: cleaver
    edge: [[0, -0.01, 0], [0, 0.03, 0]]     # across the 2 cm width, and more
    keyframes:
      - {time: 0.1, position: [0.1013, 0.0, 0.03]}
      - {time: 0.2, position: [0.1013, 0.0, -0.02]}
solver:
  dt: 0.01
  steps: 40
  rayleigh: {alpha: 0.0, beta: 0.001}      # no mass damping: the free end falls freely
  corotational: true
  precision: float32
output:
  every: 5
