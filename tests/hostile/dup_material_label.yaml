# a material label given twice inline (the second 1: would replace the first); must fail: materials.1: duplicate key 1 at lines 5 and 6
name: dup_material_label
volume: {phantom: block, spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: soft, E: 1.0e4, nu: 0.3, density: 1000.0}
  1: {name: hard, E: 1.0e9, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
