# a box as 6 numbers in one list; must fail: boundary.fixed[0].box: must be [[xmin, ymin, zmin], [xmax, ymax, zmax]]
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {box: [0, 0, 0, 1, 1, 1]}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
