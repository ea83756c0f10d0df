# A real segmentation end to end: the MNI152 2009 tissue templates that ship with nilearn, labelled
# grey matter / white matter / CSF by `python -m workflows.mni152` (`make mni152` does both steps).
# Brain tissue moduli after Budday et al. 2015 (grey 1.4 kPa, white 1.9 kPa); CSF as a very soft solid.
# The brain rests on its base (skull base) and a 5 mm indenter presses its vertex.
name: mni152
volume:
  path: ../data/mni152_tissues.nii.gz   # written by `python -m workflows.mni152`; NIfTI in mm (sform, RAS)
materials: ../tables/mni152_tissues.csv
void_labels: [0]
preprocess:
  - remove_islands: {min_voxels: 27}    # specks of a tissue inside another, and loose voxels outside
  - fill_holes: {}                      # enclosed void inside the brain
  - crop: {margin: 1}
  - resample: {spacing: 4}             # 4 mm isotropic (nearest neighbour), in the file's unit (mm); the
                                       # templates are 1 mm
mesh:
  element: hex8-bbar    # nu 0.45: plain hex8 would lock (-7.9% at nu 0.45 on the bench cantilever)
boundary:
  fixed:
    - {box: [[-1, -1, -1], [1, 1, -0.050]]}                          # base of the brain (z < -50 mm)
  displacement:
    - {box: [[-0.012, -0.040, 0.060], [0.012, -0.010, 1]], value: [0, 0, -0.005], components: [z],
       curve: {ramp: 1.0}}                                            # indenter on the vertex
solver:
  analysis: static
  corotational: true
  dt: 0.5           # two load increments: the indentation reaches 5 mm at t = 1
  steps: 2
  precision: float32
  device: auto
output:
  every: 1
