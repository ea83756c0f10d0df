# a plain anchor and alias (one material reused for a second label); must fail: line 5: YAML anchors and aliases are not allowed (found &soft)
name: anchor_alias
volume: {phantom: block, spacing: [0.01, 0.01, 0.01]}
materials:
  1: &soft {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
  2: *soft
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
