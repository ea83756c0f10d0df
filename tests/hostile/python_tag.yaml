# a !!python/object tag (arbitrary code under an unsafe loader); must fail: not valid YAML: could not determine a constructor for the tag 'tag:yaml.org,2002:python/object:os.system'
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
initial: !!python/object:os.system {}
