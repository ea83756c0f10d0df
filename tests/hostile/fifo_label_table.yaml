# a FIFO as the label table (reading it would block for ever); must fail: labels.csv: materials: is not a regular file (a FIFO)
# setup: fifo labels.csv
name: fifo_label_table
volume: {phantom: block, spacing: [0.01, 0.01, 0.01]}
materials: labels.csv
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
