# The study of issue 15: the octree steak of steak_octree.yaml under 3 muscle stiffnesses x 2 mesh levels
# (0: one hexahedron per voxel; 2: the material-aware octree) x 2 PCG tolerances = 12 cases.
#   make -j2 sweep SWEEP=workflows/sweeps/steak_study.yaml        (GPUS="0 1": one device per job)
#   snakemake --cores 2 -s workflows/Snakefile --config sweep=workflows/sweeps/steak_study.yaml
#   hexcut sweep report workflows/sweeps/steak_study.yaml          -> runs/steak_study/report.{csv,md}, a plot
name: steak_study
base: ../scenes/steak_octree.yaml
parameters:
  materials.2.E: [1.0e7, 3.0e7, 1.0e8]       # muscle [Pa]; the paper's value is 3e7
  mesh.max_level: [0, 2]
  solver.tolerance: {range: [1.0e-6, 1.0e-4], num: 2, scale: log}
# the others against the paper's muscle, on the voxel grid, at the tighter tolerance (same mesh only: the
# octree cases say n/a)
reference: {materials.2.E: 3.0e7, mesh.max_level: 0, solver.tolerance: 1.0e-6}
report: {result: max_displacement_m, against: materials.2.E}
