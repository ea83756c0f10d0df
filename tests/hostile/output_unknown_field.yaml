# an output field the solver does not compute (strain); must fail: output.fields: must be a list drawn from displacement, velocity, stress, von_mises, material_id, got ['displacement', 'strain']
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {fields: [displacement, strain], png: false, vtu: false}
