# t_end / dt beyond a float (t_end 1e300, dt 1e-300: infinitely many steps); must fail: solver.t_end: 1e+300 s over dt 1e-300 s is more steps than a number holds
name: X
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 1.0e-300, t_end: 1.0e+300, device: cpu}
output: {png: false, vtu: false}
