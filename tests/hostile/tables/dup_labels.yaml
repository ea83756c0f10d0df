# a YAML label table giving label 1 twice (read by dup_label_table.yaml); the scene must fail with: 1: duplicate key 1 at lines 2 and 4
1: {name: soft, E: 1.0e4, nu: 0.3, density: 1000.0}
2: void
1: {name: hard, E: 1.0e9, nu: 0.3, density: 1000.0}
