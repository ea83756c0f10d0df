# a volume path with a newline in it (the message must stay one line); must fail: vol\nx.npy: volume.path: file not found
name: X
volume: {path: "vol\nx.npy", spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
