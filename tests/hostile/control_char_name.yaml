# a scene name with a terminal escape sequence (the name becomes a folder); must fail: name: must be a plain name (used as a folder), got 'x\x1b[31mred'
name: "x\e[31mred"
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
