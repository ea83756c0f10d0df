# t_end shorter than one time step (t_end 0.001, dt 0.01); must fail: solver.t_end: 0.001 s is shorter than one step (dt 0.01 s): raise t_end or lower dt
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, t_end: 0.001, device: cpu}
output: {png: false, vtu: false}
