# a volume file without read permission (chmod 000); must fail: vol.npy: volume.path: file cannot be read: Permission denied (errno 13)
# setup: file vol.npy npy-ones; unreadable vol.npy
name: X
volume: {path: vol.npy, spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: cpu}
output: {png: false, vtu: false}
