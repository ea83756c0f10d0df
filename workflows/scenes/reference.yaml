# Every scene key, set to its default: what the loader uses when the key is left out. An "example" has no
# default; "default: ..." says how a derived one is found. tests/test_reference_scene.py checks both ways.
# Units: SI (m, Pa, kg/m^3, s, N).
name: reference                      # default: the file name (derived); results go to runs/<name>/
volume:
  phantom: block                     # example (one of phantom / path is required), or
                                     #   path: labels.nii.gz  (.nii/.nii.gz .nrrd .mha/.mhd .vti .npy/.npz .h5)
  size: [12, 3, 3]                   # phantoms only; default: the phantom's own size
  spacing: [0.01, 0.01, 0.01]        # example: required for phantoms and .npy/.npz; read from the header otherwise
  origin: [0.0, 0.0, 0.0]            # centre of voxel (0,0,0) in world coordinates; default: the file's, else 0
  direction: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]   # image axes as columns; default: the file's, else identity
  unit: m                            # m | mm | um for the file and these numbers (default: the file's, else m)
materials:                           # example (required): label value (or .seg.nrrd segment name) -> material, or: void
  1: {name: tissue, E: 5.0e5, nu: 0.45, density: 1050.0}
# materials: tissues.csv             # or a label table: columns label,name,E,nu,density,role (.csv or .yaml)
void_labels: [0]                     # labels that are empty space (default [0])
unknown_labels: error                # error | void: what a label without a material does
preprocess: []                       # operations in order, e.g.
#  - merge: {labels: [3, 4], into: 2}
#  - drop: {labels: [7]}
#  - remove_islands: {min_voxels: 50}          # or {min_voxels: {1: 50, 2: 200}}; labels: [..]; connectivity: 6|18|26
#  - fill_holes: {max_voxels: 1000}            # default: holes of any size; connectivity: 6|18|26 (default 6)
#  - open: {radius: 1, labels: [1]}
#  - close: {radius: 1}                       # labels: as for open
#  - crop: {margin: 2}
#  - resample: {spacing: isotropic}            # or {spacing: S}: S in the volume's unit, or in unit: m|mm|um
#  - keep: {largest: 1}                        # the N largest connected pieces; connectivity: 6|18|26 (default 26)
#  - remove_unheld                             # drop the pieces no boundary entry (fixed/displacement) touches
#  every operation takes allow_vanish: true: a label it removes entirely (named in a note) is then no error
#  where that label has a material (default false: an error naming the operation and the label)
mesh:
  coarsen: 1                         # one hexahedron per coarsen^3 voxels (block majority label)
  max_level: 0                       # > 0: material-aware octree, leaves of up to 2^max_level voxels
  min_subdomain_voxels: 1            # smaller connected pieces of one material are ...
  small_subdomains: merge            # ... merged into their neighbour, or dropped
  refine: []                         # boxes kept at the finest level: [{box: [[x0, y0, z0], [x1, y1, z1]]}]
  blade_refinement: ahead            # ahead (blades' scripted paths kept at level 0) | on_contact (the run
                                     # refines the coarse elements a sweep meets)
  element: hex8                      # hex8 (full integration) | hex8-bbar (mean dilatation: no volumetric
                                     # locking; use it for nu >= 0.45, benchmarks/RESULTS.md bench_locking)
boundary:                            # example (no default: nothing held)
  fixed:                             # each entry: exactly one of label: L, box: [[x0, y0, z0], [x1, y1, z1]]
    - {face: xmin}                   # or face: xmin..zmax; optional components: [x, y, z]; for a face, optional
                                     # within: N (element edges): the nodes within N of that plane
  displacement:                      # prescribed motion: value [m] times its curve; label: / box: / face: (within:)
    - {face: xmax, value: [0.0, 0.0, -0.01], components: [z], curve: {ramp: 0.2}}
loads:                               # example (no default: no load)
  gravity: {acceleration: [0, 0, -9.81]}          # curve: optional (every load's curve defaults to constant)
  traction:                          # [Pa] on outer-surface faces whose 4 nodes lie in the selection: label: / box: /
                                     # face: (within: N), as for boundary
    - {box: [[0.0, -1, 0.0249], [0.06, 1, 1]], value: [0, 0, -200.0], curve: [[0, 0], [0.1, 1], [0.3, 1]]}
  point:                             # [N] on the nearest node
    - {at: [0.06, 0.015, 0.015], force: [0, 0.1, 0], curve: constant}
blades:                              # example (no default: no blade): scripted blades, each with a unique name:
                                     # a scalpel that enters from above, draws along x and leaves
  - name: scalpel
    length: 0.02                     # a straight edge [m] from the tip at the blade frame's origin up its +z; or
                                     #   edge: [[0, 0, 0], [0, 0.002, 0.02]]  (>= 2 points [m] in the blade frame,
                                     #   the tip first, none repeated)
    keyframes:                       # >= 1, times increasing; each time: [s], position: [m] (the blade frame's
                                     # origin, world), rotation: [rx, ry, rz] (axis * angle [rad], blade -> world;
                                     # default [0, 0, 0]) or rotation_deg: the same in degrees; neighbouring
                                     # rotations differ by under pi (the blade turns the short way)
      - {time: 0.0, position: [0.01, 0.015, 0.03]}
      - {time: 0.1, position: [0.01, 0.015, 0.01], rotation: [0.0, 0.0, 0.0]}
      - {time: 0.5, position: [0.10, 0.015, 0.01], rotation_deg: [0.0, 20.0, 0.0]}
      - {time: 0.6, position: [0.10, 0.015, 0.03], rotation_deg: [0.0, 20.0, 0.0]}
    interpolation: smooth            # linear | smooth (Catmull-Rom; at rest at the first and last keyframe)
    depth: 0.015                     # only the first 0.015 m of the edge from the tip cuts (default: all of it)
    start: 0.0                       # active from (default: the first keyframe's time) ...
    end: 0.6                         # ... until (default: the last keyframe's time); the pose is held outside them
cutting:
  refine_below_voxel: 0              # 0-3: cut on faces 2^-k a voxel apart (elements along the blades split below
                                     # the voxel; needs blades); 0 cuts voxel faces
initial:
  velocity: [0.0, 0.0, 0.0]
solver:
  analysis: dynamic                  # dynamic (backward Euler) | static (no inertia)
  corotational: true                 # warped stiffness (large rotations); false = linear elasticity
  dt: 0.01                           # [s]
  steps: 100                         # or t_end: T [s] instead: steps = round(T / dt) (derived; a note when rounded)
  rayleigh: {alpha: 0.0, beta: 0.0}  # C = alpha M + beta K (e.g. {alpha: 0.5, beta: 0.001})
  tolerance: 1.0e-6                  # PCG relative residual, judged in float64 (default 1e-6 float32, 1e-8 float64)
  max_iterations: 10000              # PCG iterations per solve; a solve that reaches them has failed
  nonlinear_iterations: 10           # static co-rotational only
  nonlinear_tolerance: 1.0e-6
  load_step_halving: 0               # static co-rotational: most times a failed load step is split in two
  anderson_depth: 5                  # static co-rotational: Anderson mixing of the last N fixed-point iterates (0: off)
  on_failure: error                  # error | warn | continue: a solve that did not converge stops the run
                                     # (state before it kept in results.h5.partial), or is marked and the run goes on
  precision: float32                 # float32 (float32 iterations, float64 answer) | float64
  preconditioner: multigrid          # multigrid (geometric V-cycle) | amg (pyamg smoothed aggregation; pyamg on the host) | jacobi; hybrid domain solves: multigrid, else Jacobi
  multigrid_smoothing: off           # off | on | auto: smoothed prolongations across stiffness jumps (auto: contrast >= 100, <= 60k elements)
  multigrid_coarse: galerkin         # galerkin (P^T A P) | rediscretised (coarse cells as hexahedra of Voigt-averaged material; measured worse)
  crack_smoothing: 0                 # after a cut, smooth the fine transfer at the crack and N element rings around it (0: off; RESULTS.md)
  deflation: auto                    # auto | off: deflate the rigid motions of stiff clusters hinged on 100x softer tissue (any preconditioner)
  device: auto                       # auto | cpu | cuda
  reproducible: true                 # fixed-order sums: bit-identical runs on CUDA (false: float atomics, faster)
  coupling: monolithic               # monolithic | hybrid (experimental: sub-domains coupled by the EFG overlap)
  overlap_layers: 2                  # hybrid: element rings each side of an interface
  coupling_iterations: 20            # hybrid: most coupling iterations per solve (each one domain-parallel solve)
  coupling_tolerance: 1.0e-3         # hybrid: stop when the interface residual fell by this factor
  coupling_memory: 100               # hybrid: interface directions remembered across steps
  coupling_warmup: 60                # hybrid: most iterations of a solve that starts with no memory
output:
  every: 1                           # fields every N steps (and the last), each with a checkpoint
  checkpoint_every: null             # N: also checkpoint every N steps in between (null: only with outputs)
  fields: [displacement, velocity, stress, von_mises, material_id]
  png: true
  vtu: true                          # the mesh series (false: none), in format:
  format: vtu                        # vtu (per-step VTU + results.pvd) or vtkhdf (one post/results.vtkhdf; not with blades)
