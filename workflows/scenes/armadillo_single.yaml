# armadillo_single_cut.yaml uncut, to compare steps against (issue 14): the same Armadillo in three regions,
# materials, boundary and solver, and the same mesh, which keeps the scalpel's scripted path at the finest level.
# Only the scalpel's keyframes move past the run's end (30 steps of 10 ms, to 0.3 s), so it never reaches the body.
name: armadillo_single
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
      - {time: 1.0, position: [0.090, -0.01, 0.08]}
      - {time: 1.2, position: [0.090, 0.17, 0.08]}
solver:
  analysis: dynamic
  corotational: true
  dt: 0.01
  steps: 30
  rayleigh: {alpha: 2.0, beta: 0.001}
  precision: float32
output:
  every: 5
