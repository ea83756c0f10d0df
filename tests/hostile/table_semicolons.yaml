# a label table separated by semicolons (a European spreadsheet's CSV); must fail: semicolons.csv: header: one column 'label;name;E;nu;density': separate the columns with commas
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials: tables/semicolons.csv
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
