# a CSV label table giving label 1 twice; must fail: dup_labels.csv: row 3.label: label 1 is given twice (also at row 2)
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials: tables/dup_labels.csv
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
