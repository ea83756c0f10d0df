"""Volumetric locking: plain hex8 against the mean-dilatation hex8-bbar on a near-incompressible cantilever.

The beam of tests/test_static.py: 0.2 x 0.04 x 0.04 m, E = 1e9 Pa, clamped at xmin (all DoFs), an end
shear traction of -1e4 Pa (z) on xmax; 40x4x4 elements (0.005 x 0.01 x 0.01 m). Tip deflection = the
load-weighted mean u_z of the loaded face (compliance over total load; in the limit the face's mean).

    python -m benchmarks.bench_locking              # the table: Simulation (Warp, CPU, float64) per nu x element
    python -m benchmarks.bench_locking --compare    # 40x4x4 direct solves of B-bar, SRI and incompatible modes
    python -m benchmarks.bench_locking --reference  # the converged reference (minutes: ~140k-DoF direct solves)

The reference: scipy sparse direct solves (NumPy assembly) of the same beam on 40x4x4, 80x8x8, 120x12x12
and 160x16x16 (up to 140k DoFs) with incompatible modes, which converge monotonically from below, and
Richardson extrapolation d = d_inf + C h^p through the three finest meshes with p fitted to them (three
meshes, three unknowns; the clamped edges carry a stress singularity, so p is ~1.1-1.25, not 2). Checked
by the same extrapolation through the three coarsest meshes and by an independent discretisation, B-bar on
the same meshes fitted as d_inf + a h^2 + b h^p (its O(h^2) error from above and the singular one from
below cross over on these meshes, so a plain three-mesh Richardson of B-bar is not monotone); the larger
of the two differences is printed as the reference's uncertainty.

The study-only formulations (``--compare``; not selectable in scenes):

* ``sri``: selective reduced integration of the lambda term: mu part by 2x2x2 Gauss, lambda part at the
  centre (1 point), i.e. lambda int (div)(div) dV with the mean divergence;
* ``im``: Wilson's incompatible modes, Taylor's correction (bubble gradients with the centre Jacobian),
  9 internal DoFs statically condensed: still one 24x24 matrix per material.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy import optimize, sparse
from scipy.sparse.linalg import splu

from benchmarks.records import append_records, command_line, record
from simulate import hex8
from simulate.boundary import BoundaryConditions, Constraint, Selection, Traction, resolve
from simulate.model import Material, Model
from simulate.voxel_mesh import voxel_hex_mesh

L, H, E, TRACTION = 0.2, 0.04, 1e9, -1e4
NUS = (0.3, 0.45, 0.49, 0.499)
BASE = 4  #: elements through the depth of the benchmark mesh (40x4x4)

#: Converged tip deflection [m] per nu: `python -m benchmarks.bench_locking --reference` (module docstring).
REFERENCE = {0.3: -2.03526e-04, 0.45: -2.00568e-04, 0.49: -1.99393e-04, 0.499: -1.99044e-04}
#: Its relative uncertainty (the larger disagreement of the two checks, same command).
REFERENCE_UNCERTAINTY = {0.3: 7.1e-05, 0.45: 1.1e-04, 0.49: 2.3e-04, 0.499: 6.2e-04}

#: Float64 PCG at nu = 0.499 stalls near a 1e-9 true relative residual (cond ~ 1e7): 1e-13 is out of reach.
TOLERANCE = 1e-9


def cantilever(n: int, nu: float, element: str = "hex8"):
    """(Model, ResolvedBoundary) of the beam with 10n x n x n elements."""
    spacing = np.array([L / (10 * n), H / n, H / n])
    mesh = voxel_hex_mesh(np.ones((10 * n, n, n), np.int32), spacing, np.zeros(3), np.eye(3), {1: 0})
    model = Model(mesh=mesh, materials=(Material("m", 1, E, nu, 1000.0),), element=element)
    bc = BoundaryConditions(
        constraints=(Constraint(Selection(face="xmin")),),
        tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, TRACTION)),),
    )
    return model, resolve(mesh, bc, model.lumped_mass())


def tip_deflection(rb, u: np.ndarray) -> float:
    fz = rb.forces_at(1.0)[:, 2]
    return float(fz @ u[:, 2] / fz.sum())


# --- study-only element matrices (NumPy) -------------------------------------------------------------


def _sri_stiffness(X: np.ndarray, E_: float, nu: float) -> np.ndarray:
    pts, wts = hex8.gauss_2x2x2()
    G, detJ = hex8.physical_gradients(X, pts)
    B = hex8.strain_displacement(G)
    lam, _ = hex8.lame_parameters(E_, nu)
    C_mu = hex8.isotropic_elasticity(E_, nu)
    C_mu[:3, :3] -= lam
    G0, det0 = hex8.physical_gradients(X, np.zeros((1, 3)))
    div0 = G0[0].ravel()  # divergence row at the centre: [dN0/dx, dN0/dy, dN0/dz, dN1/dx, ...]
    return np.einsum("q,qji,jk,qkl->il", wts * detJ, B, C_mu, B) + lam * 8.0 * det0[0] * np.outer(div0, div0)


def _im_stiffness(X: np.ndarray, E_: float, nu: float) -> np.ndarray:
    pts, wts = hex8.gauss_2x2x2()
    G, detJ = hex8.physical_gradients(X, pts)
    B = hex8.strain_displacement(G)
    J0 = X.T @ hex8.shape_gradients_reference(np.zeros((1, 3)))[0]
    J0inv, det0 = np.linalg.inv(J0), np.linalg.det(J0)
    Ga = np.zeros((len(pts), 3, 3))  # gradients of the bubbles 1 - xi_k^2 (Taylor: centre Jacobian)
    for k in range(3):
        d = np.zeros((len(pts), 3))
        d[:, k] = -2.0 * pts[:, k]
        Ga[:, k] = d @ J0inv
    Ga *= (det0 / detJ)[:, None, None]
    Ba = hex8.strain_displacement(Ga)
    C = hex8.isotropic_elasticity(E_, nu)
    w = wts * detJ
    Kuu = np.einsum("q,qji,jk,qkl->il", w, B, C, B)
    Kua = np.einsum("q,qji,jk,qkl->il", w, B, C, Ba)
    Kaa = np.einsum("q,qji,jk,qkl->il", w, Ba, C, Ba)
    return Kuu - Kua @ np.linalg.solve(Kaa, Kua.T)


def element_matrix(X: np.ndarray, nu: float, element: str) -> np.ndarray:
    if element == "sri":
        return _sri_stiffness(X, E, nu)
    if element == "im":
        return _im_stiffness(X, E, nu)
    return hex8.element_stiffness(X, E, nu, element)


def direct_tip(n: int, nu: float, element: str) -> float:
    """Tip deflection of the 10n x n x n beam by NumPy assembly and a sparse direct solve."""
    model, rb = cantilever(n, nu)
    m = model.mesh
    Ke = element_matrix(m.reference_hex, nu, element)
    dof = (3 * m.hexes[:, :, None] + np.arange(3)).reshape(m.n_elements, 24)
    rows = np.repeat(dof, 24, axis=1).ravel()
    cols = np.tile(dof, (1, 24)).ravel()
    vals = (m.scale[:, None] * Ke.ravel()[None]).ravel()
    K = sparse.csr_matrix((vals, (rows, cols)), shape=(3 * m.n_nodes,) * 2)
    f = rb.forces_at(1.0).ravel()
    free = rb.free_mask.ravel() > 0
    u = np.zeros(3 * m.n_nodes)
    lu = splu(
        K[free][:, free].tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
    )
    u[free] = lu.solve(f[free])
    return tip_deflection(rb, u.reshape(-1, 3))


def richardson(ns, ds) -> tuple[float, float]:
    """(limit, p) of d = d_inf + C h^p through three meshes n (h ~ 1/n); NaN where not monotone."""
    h = 1.0 / np.asarray(ns, dtype=np.float64)
    d = np.asarray(ds, dtype=np.float64)
    r = (d[0] - d[1]) / (d[1] - d[2])
    g = lambda p: (h[0] ** p - h[1] ** p) / (h[1] ** p - h[2] ** p) - r  # noqa: E731
    if not (r > 0 and g(0.05) * g(12.0) < 0):
        return float("nan"), float("nan")
    p = optimize.brentq(g, 0.05, 12.0, xtol=1e-12)
    C = (d[1] - d[2]) / (h[1] ** p - h[2] ** p)
    return float(d[2] - C * h[2] ** p), float(p)


def _command() -> str:
    return command_line("benchmarks.bench_locking")


def derive_reference(levels=(4, 8, 12, 16)) -> dict:
    """REFERENCE[nu]: incompatible modes on 40x4x4 ... 160x16x16, Richardson through the three finest meshes
    (p fitted); checked against the same extrapolation through the three coarsest meshes and against B-bar
    (whose finest meshes mix an O(h^2) error from above with the singular one from below, so its own
    three-mesh Richardson is not monotone: fitted instead as d_inf + a h^2 + b h^p with IM's p)."""
    out, records = {}, []
    h = 1.0 / np.asarray(levels, dtype=np.float64)
    for nu in NUS:
        im = [direct_tip(n, nu, "im") for n in levels]
        bb = [direct_tip(n, nu, "hex8-bbar") for n in levels]
        ref, p = richardson(levels[-3:], im[-3:])
        coarse, p_coarse = richardson(levels[:3], im[:3])
        A = np.stack([np.ones(3), h[-3:] ** 2, h[-3:] ** p], axis=1)
        bbar_limit = float(np.linalg.solve(A, bb[-3:])[0])
        spread = max(abs(coarse / ref - 1.0), abs(bbar_limit / ref - 1.0))
        for name, ds in (("im", im), ("hex8-bbar", bb)):
            cells = [f"{10 * n}x{n}x{n} {d:.7e}" for n, d in zip(levels, ds, strict=True)]
            print(f"nu {nu}: {name:>9}: " + "  ".join(cells), flush=True)
        print(
            f"nu {nu}: reference {ref:.6e} (IM Richardson, p = {p:.2f}); IM through the coarsest three "
            f"{coarse:.6e} (p = {p_coarse:.2f}); B-bar d + a h^2 + b h^p {bbar_limit:.6e}; "
            f"uncertainty {spread:.1e}",
            flush=True,
        )
        records.append(
            record(
                "locking_reference",
                device="cpu",
                elements=None,
                dofs=None,
                steps_per_s=None,
                iterations=None,
                error=None,
                peak_memory_bytes=None,
                command=_command(),
                nu=nu,
                levels=list(levels),
                im=im,
                **{"hex8-bbar": bb},
                reference=ref,
                p=p,
                im_coarse_limit=coarse,
                bbar_limit=bbar_limit,
                uncertainty=spread,
            )
        )
        out[nu] = ref
    append_records(Path("benchmarks/results.jsonl"), records)
    print("REFERENCE = {" + ", ".join(f"{nu}: {v:.5e}" for nu, v in out.items()) + "}")
    return out


def compare() -> None:
    print("| nu | " + " | ".join(("hex8", "hex8-bbar", "sri", "im")) + " |")
    print("| ---: |" + " ---: |" * 4)
    for nu in NUS:
        cells = []
        for element in ("hex8", "hex8-bbar", "sri", "im"):
            d = direct_tip(BASE, nu, element)
            cells.append(f"{d:.4e} ({100 * (d / REFERENCE[nu] - 1):+.2f}%)")
        print(f"| {nu} | " + " | ".join(cells) + " |", flush=True)


def simulate_table(repeats: int = 3) -> list[dict]:
    import warp as wp

    from simulate.settings import SolverSettings
    from simulate.simulation import Simulation

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    settings = SolverSettings(
        analysis="static",
        corotational=False,
        dt=1.0,
        steps=1,
        tolerance=TOLERANCE,
        max_iterations=20000,
        precision="float64",
    )
    records = []
    print("| nu | element | tip deflection [m] | error vs reference | CG iterations | time per step |")
    print("| ---: | --- | ---: | ---: | ---: | ---: |")
    for nu in NUS:
        for element in hex8.ELEMENTS:
            model, rb = cantilever(BASE, nu, element)
            walls, stats = [], None
            for _ in range(repeats + 1):  # the first one warms the kernels and is not timed
                sim = Simulation(model, rb, settings, device="cpu")
                t0 = time.perf_counter()
                stats = sim.step()
                walls.append(time.perf_counter() - t0)
            tip = tip_deflection(rb, sim.displacement())
            ref = REFERENCE[nu]
            step_s = float(np.median(walls[1:]))
            rec = record(
                "locking",
                device="cpu",
                elements=model.mesh.n_elements,
                dofs=3 * model.mesh.n_nodes,
                steps_per_s=1.0 / step_s,
                iterations=stats.cg_iterations,
                error=tip / ref - 1.0,
                error_measure="tip_deflection_rel_vs_reference",
                peak_memory_bytes=None,
                command=_command(),
                element=element,
                nu=nu,
                tip_deflection=tip,
                reference=ref,
                converged=bool(stats.converged),
                residual=stats.residual,
                tolerance=TOLERANCE,
                precision="float64",
                step_s=step_s,
                repeats=repeats,
            )
            records.append(rec)
            print(
                f"| {nu} | {element} | {tip:.4e} | {100 * rec['error']:+.1f}% | {stats.cg_iterations}"
                f"{'' if stats.converged else ' (not converged)'} | {1e3 * rec['step_s']:.0f} ms |",
                flush=True,
            )
    append_records(Path("benchmarks/results.jsonl"), records)
    return records


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reference", action="store_true", help="derive the converged reference (minutes)")
    p.add_argument("--compare", action="store_true", help="40x4x4 direct solves of the candidate formulations")
    p.add_argument("--repeats", type=int, default=3, help="timed static steps per row (median)")
    args = p.parse_args(argv)
    if args.reference:
        derive_reference()
    elif args.compare:
        compare()
    else:
        simulate_table(args.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
