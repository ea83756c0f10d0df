# a label table without read permission (chmod 000); must fail: t.csv: materials: label table file cannot be read: Permission denied (errno 13)
# setup: file t.csv csv-ok; unreadable t.csv
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials: t.csv
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
