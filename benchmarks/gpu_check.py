"""Correctness on a CUDA device before timing it: the same checks the CPU tests make, against NumPy/CPU.

    python -m benchmarks.gpu_check       # exits 1 if any check fails

1. element forces and rotations on cuda vs the NumPy reference (float32 and float64, random large motion);
2. the tiled float64 inner product vs NumPy on a size that is not a multiple of the block;
3. a static cantilever solved on cuda vs the same solve on the CPU (float64).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("WARP_CACHE_PATH", str(Path(__file__).resolve().parents[1] / ".warp-cache"))
import warp as wp  # noqa: E402

from simulate import corotation  # noqa: E402
from simulate.boundary import BoundaryConditions, Constraint, Selection, Traction, resolve  # noqa: E402
from simulate.kernels.elastic import elastic_kernels, element_forces, element_rotations  # noqa: E402
from simulate.kernels.pcg import inner_product  # noqa: E402
from simulate.model import Material, Model  # noqa: E402
from simulate.settings import SolverSettings  # noqa: E402
from simulate.simulation import Simulation  # noqa: E402
from simulate.voxel_mesh import voxel_hex_mesh  # noqa: E402


def block(shape, spacing=(0.01, 0.012, 0.008)):
    mesh = voxel_hex_mesh(np.ones(shape, np.int32), np.array(spacing), np.zeros(3), np.eye(3), {1: 0})
    return Model(mesh, (Material("m", 1, 1e6, 0.3, 1000.0),))


def check_forces(device, scalar, rng) -> float:
    model = block((6, 5, 4))
    m = model.mesh
    X = m.nodes
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    u = (X - X.mean(0)) @ (q @ (np.eye(3) + 0.05 * rng.normal(size=(3, 3)))).T + X.mean(0) - X
    k = elastic_kernels(scalar)
    npd = np.float64 if scalar == wp.float64 else np.float32
    A = lambda a, t=k.vec3: wp.array(np.ascontiguousarray(a, dtype=npd), dtype=t, device=device)  # noqa: E731
    hexes = wp.array(m.hexes, dtype=wp.int32, device=device)
    mat = wp.array(m.material, dtype=wp.int32, device=device)
    scale = wp.array(m.scale.astype(npd), dtype=scalar, device=device)
    K = wp.array(model.reference_stiffness().astype(npd), dtype=k.mat33, device=device)
    R = wp.zeros(m.n_elements, dtype=k.mat33, device=device)
    f = wp.zeros(m.n_nodes, dtype=k.vec3, device=device)
    kv = wp.zeros(m.n_nodes, dtype=k.vec3, device=device)
    en = wp.zeros(m.n_elements, dtype=scalar, device=device)
    element_rotations(A(X), A(u), hexes, scale, A(model.reference_center_gradients()), R,
                      tol=1e-12 if scalar == wp.float64 else 1e-6)
    element_forces(A(X), A(u), A(np.zeros_like(u)), hexes, mat, scale, K, R, f, kv, en)
    G = model.reference_center_gradients()[None] / m.scale[:, None, None]
    x_e = (X + u)[m.hexes]
    Rr = corotation.polar_rotation(corotation.deformation_gradient(x_e, G))
    fe, _ = corotation.corotated_forces(X[m.hexes], x_e, Rr, model.reference_stiffness()[0], m.scale)
    ref = np.zeros_like(u)
    np.add.at(ref, m.hexes.reshape(-1), fe.reshape(-1, 3))
    return float(np.linalg.norm(f.numpy() - ref) / np.linalg.norm(ref))


def check_dot(device, rng) -> float:
    n = 1_000_003
    a = rng.normal(size=(n, 3)).astype(np.float32)
    b = rng.normal(size=(n, 3)).astype(np.float32)
    out = wp.zeros(2, dtype=wp.float64, device=device)
    inner_product(wp.array(a, dtype=wp.vec3, device=device), wp.array(b, dtype=wp.vec3, device=device), out, 1)
    ref = float(np.sum(a.astype(np.float64) * b))
    return abs(float(out.numpy()[1]) - ref) / abs(ref)


def check_static_solve(device) -> float:
    model = block((20, 4, 4), (0.01, 0.01, 0.01))
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),),
                            tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, -1e4)),))
    rb = resolve(model.mesh, bc, model.lumped_mass())
    s = SolverSettings(analysis="static", corotational=False, dt=1.0, steps=1, tolerance=1e-12,
                       max_iterations=5000, precision="float64")
    out = []
    for dev in ("cpu", device):
        sim = Simulation(model, rb, s, device=dev)
        sim.step()
        out.append(sim.displacement())
    return float(np.linalg.norm(out[1] - out[0]) / np.linalg.norm(out[0]))


def main() -> int:
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    if not wp.is_cuda_available():
        print("gpu_check: no CUDA device", file=sys.stderr)
        return 2
    device = "cuda:0"
    rng = np.random.default_rng(7)
    checks = {
        "forces float64 vs numpy": (check_forces(device, wp.float64, rng), 1e-10),
        "forces float32 vs numpy": (check_forces(device, wp.float32, rng), 2e-4),
        "tiled dot vs numpy": (check_dot(device, rng), 1e-6),
        "static cantilever cuda vs cpu (fp64)": (check_static_solve(device), 1e-9),
    }
    ok = True
    for name, (err, tol) in checks.items():
        good = np.isfinite(err) and err <= tol
        ok &= good
        print(f"gpu_check: {name:40s} rel err {err:.2e} (tol {tol:.0e}) {'ok' if good else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
