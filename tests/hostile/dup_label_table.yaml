# a scene whose YAML label table repeats label 1 (tables/dup_labels.yaml); must fail: dup_labels.yaml: 1: duplicate key 1 at lines 2 and 4
name: dup_label_table
volume: {phantom: block, spacing: [0.01, 0.01, 0.01]}
materials: tables/dup_labels.yaml
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
