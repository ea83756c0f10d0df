# The paper's Figure 12: "a large-scale cutting operation in a single FEM domain" of the three-material Armadillo.
# The figure (`make armadillo`: workflows/armadillo.py --layout regions voxelises armadillo.off from Debian's
# libcgal-demo at 4 mm) is three regions by height, each one material: the legs, the torso (from the hips at 7 cm
# to the shoulders at 13.2 cm) and the head with the raised arms. It stands on its feet and is cut by an upright
# scalpel, its tip 8 cm above the ground and its edge 4.5 cm long, drawn from the back to the front at x = 9 cm
# (between two voxel columns): a slit through the whole torso, in the torso alone. (armadillo_cut.yaml cuts the
# layered figure, skin over flesh over a core, through all three.)
name: armadillo_single_cut
volume:
  path: ../data/armadillo_regions.nii.gz
materials:
  1: {name: legs,  E: 5.0e6, nu: 0.4, density: 1100.0}
  2: {name: torso, E: 1.0e6, nu: 0.45, density: 1050.0}
  3: {name: head,  E: 2.0e6, nu: 0.4, density: 1100.0}
void_labels: [0]
mesh:
  max_level: 2               # an octree; the scalpel's path stays at the finest level
  element: hex8-bbar         # nu 0.45: the locking-free element
boundary:
  fixed:
    - {face: zmin, within: 2}                  # the feet stand on the ground
loads:
  gravity: {acceleration: [0, 0, -9.81]}
blades:
  - name: scalpel
    length: 0.045
    keyframes:
      - {time: 0.0, position: [0.090, -0.01, 0.08]}
      - {time: 0.2, position: [0.090, 0.17, 0.08]}
solver:
  analysis: dynamic
  corotational: true
  dt: 0.01
  steps: 30
  rayleigh: {alpha: 2.0, beta: 0.001}
  precision: float32
output:
  every: 5
