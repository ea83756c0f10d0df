"""The smallest relative residual float64 can reach in a scene's first step, by a direct solve (a diagnostic; no
record written).

    python -m benchmarks.residual_floor SCENE.yaml OUT

Runs the scene's preprocess and mesh stages into OUT, assembles the first dynamic step's operator from rest
(c_mass M + c_stiff K on the free DoFs, as simulate.multigrid.assembled_operator and simulation.step_coefficients
have it) and its load b = dt^2 f(dt), solves A y = b with SciPy's sparse LU in float64, and prints
|b - A y| / |b| beside the scene's solver.tolerance: where the direct solve's residual is above the tolerance, no
iterative solve can meet it either (its PCG then stops on stagnation). Also prints max_i (|A| |y|)_i / max |b|,
the size of the products whose rounding (about 1e-16 of it) the residual carries. Static scenes, prescribed
displacements and a start away from rest are outside it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import spsolve


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print(__doc__)
        return 2
    scene_path, out = Path(argv[0]), Path(argv[1])
    from pipeline.cli import main as hexcut
    from pipeline.scene import load_scene
    from simulate.boundary import resolve
    from simulate.model import read_model
    from simulate.multigrid import assembled_operator
    from simulate.simulation import step_coefficients

    for stage in ("preprocess", "mesh"):
        rc = hexcut([stage, str(scene_path), "--out", str(out)])
        if rc:
            return rc
    scene = load_scene(scene_path)
    s = scene.solver
    if s.analysis != "dynamic":
        print("residual_floor: a dynamic scene's first step only")
        return 2
    model = read_model(out / "model.h5")
    mesh, c = model.mesh, model.constraints
    mass = model.lumped_mass()
    boundary = resolve(mesh, scene.boundary, mass)
    free = np.asarray(boundary.free_mask, np.float64).copy()
    C = c.matrix(mesh.n_nodes) if c.count else None
    f = np.asarray(boundary.forces_at(s.dt), np.float64)
    if C is not None:  # hanging nodes follow their masters: their masses and loads sit there
        free[c.node] = 0.0
        mass, f = C.T @ mass, C.T @ f
    c_mass, c_stiff = step_coefficients(s)
    A = assembled_operator(mesh.hexes, mesh.material, mesh.scale, model.reference_stiffness(), mass, free, C,
                           c_mass, c_stiff)
    A = (A + sparse.diags((free.reshape(-1) == 0.0).astype(np.float64))).tocsc()  # identity rows where held
    b = (s.dt * s.dt * f * free).reshape(-1)
    y = spsolve(A, b)
    r = b - A @ y
    moduli = sorted({m.E for m in model.materials})
    print(f"{scene_path}: {mesh.n_elements} elements, E {moduli[0]:.3g}..{moduli[-1]:.3g} Pa; direct solve in "
          f"float64: |b - A y| / |b| = {np.linalg.norm(r) / np.linalg.norm(b):.3g} (solver.tolerance "
          f"{s.tolerance:.3g}); max (|A| |y|) / max |b| = {(abs(A) @ abs(y)).max() / abs(b).max():.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
