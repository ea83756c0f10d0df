# Every scene key, with its default where it has one. Units: SI (m, Pa, kg/m^3, s, N).
name: reference                      # default: the file name; results go to runs/<name>/
volume:
  phantom: block                     # or  path: labels.nii.gz  (.nii/.nii.gz .nrrd .mha/.mhd .vti .npy/.npz .h5)
  size: [12, 3, 3]                   # phantoms only
  spacing: [0.01, 0.01, 0.01]        # required for phantoms and .npy/.npz; read from the header otherwise
  origin: [0.0, 0.0, 0.0]            # centre of voxel (0,0,0) in world coordinates (npy/npz/phantoms)
  direction: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]   # image axes as columns (npy/npz/phantoms)
materials:                           # label value -> material; every non-void label needs one
  1: {name: tissue, E: 5.0e5, nu: 0.45, density: 1050.0}
void_labels: [0]                     # labels that are empty space (default [0])
mesh:
  coarsen: 1                         # one hexahedron per coarsen^3 voxels (block majority label)
boundary:
  fixed:                             # each entry: exactly one of label / box / face; optional components
    - {face: xmin}
  displacement:                      # prescribed motion: value [m] times its curve
    - {face: xmax, value: [0.0, 0.0, -0.01], components: [z], curve: {ramp: 0.2}}
loads:
  gravity: {acceleration: [0, 0, -9.81]}          # curve optional
  traction:                          # [Pa] on boundary faces whose 4 nodes lie in the selection
    - {box: [[0.0, -1, 0.0249], [0.06, 1, 1]], value: [0, 0, -200.0], curve: [[0, 0], [0.1, 1], [0.3, 1]]}
  point:                             # [N] on the nearest node
    - {at: [0.06, 0.015, 0.015], force: [0, 0.1, 0], curve: constant}
initial:
  velocity: [0.0, 0.0, 0.0]
solver:
  analysis: dynamic                  # dynamic (backward Euler) | static (no inertia)
  corotational: true                 # warped stiffness (large rotations); false = linear elasticity
  dt: 0.01                           # [s]
  steps: 30                          # or t_end: 0.3
  rayleigh: {alpha: 0.5, beta: 0.001}   # C = alpha M + beta K
  tolerance: 1.0e-4                  # PCG relative residual (default 1e-4 float32, 1e-8 float64)
  max_iterations: 1000
  nonlinear_iterations: 10           # static co-rotational only
  nonlinear_tolerance: 1.0e-6
  precision: float32                 # float32 | float64
  device: auto                       # auto | cpu | cuda
output:
  every: 5                           # fields every N steps (and the last)
  fields: [displacement, velocity, stress, von_mises, material_id]
  png: true
  vtu: true
