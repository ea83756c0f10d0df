# the scene file named as its own volume; must fail: self_volume.yaml: volume.path: unsupported format '.yaml'
# stage: preprocess
name: X
volume: {path: self_volume.yaml}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
