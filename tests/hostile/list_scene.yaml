# a scene that is a YAML list, not a mapping; must fail: <top>: a scene is a mapping of sections (volume:, materials:, solver:, ...), got a list
- volume: {phantom: block, spacing: [0.01, 0.01, 0.01]}
- materials: {1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}}
