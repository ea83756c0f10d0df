# a directory as the label table (materials: labels_dir.csv); must fail: labels_dir.csv: materials: is a directory, not a file
# setup: dir labels_dir.csv
name: dir_label_table
volume: {phantom: block, spacing: [0.01, 0.01, 0.01]}
materials: labels_dir.csv
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
