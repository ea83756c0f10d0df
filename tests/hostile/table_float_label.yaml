# a label table row with label 1.5; must fail: float_label.csv: row 2.label: a label is an integer (a voxel value) or a segment name, got '1.5'
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials: tables/float_label.csv
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
