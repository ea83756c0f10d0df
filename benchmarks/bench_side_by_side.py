"""Side by side: one implicit step's linear system of bench_step's heterogeneous block, solved on one
device in one process by warp.fem's assembled path, by scikit-fem + pyamg, and by hexcut's own solver.

    python -m benchmarks.bench_side_by_side --n 8 16                        # CPU, this machine
    python -m benchmarks.bench_side_by_side --device cuda --n 32 64 100      # on the GPU machine
    python -m benchmarks.bench_side_by_side --plot                           # benchmarks/side_by_side.png

The problem is bench_step's (its ``steak_block``, ``boundary`` and ``settings``): n^3 hexahedra of 2 mm,
bone / muscle / fat (E 9e8 / 3e7 / 3e7 Pa, nu 0.333, density 1900 / 1060 / 920), clamped at zmin,
gravity plus the top press ramped over 0.05 s, dt = 1/60 s, Rayleigh alpha 1, beta 1e-4. Its first
backward-Euler step from rest (rotations the identity, so K_R = K) solves

    A dv = b,   A = (1 + alpha dt) M + (beta dt + dt^2) K,   b = dt f_ext(dt),   u = dt dv

over the free DoFs, M the row-sum lumped mass (hexcut's), K the trilinear hexahedron's stiffness by
2x2x2 Gauss with each cell's Lame parameters. Every solver gets the same b (the nodal forces hexcut's
boundary resolution gives), the same clamped DoFs and starts from zero:

(a) ``warp.fem``: a Grid3D of the same cells, ``fem.integrate`` of the elasticity form (per-cell Lame
    parameters in a degree-0 field, RegularQuadrature order 2) and of the mass form (per-cell density;
    Lobatto points at the cell corners, i.e. the same row-sum lumped mass) into BSR (3x3 blocks), summed
    (bsr_axpy), Dirichlet rows and columns by ``fem.project_linear_system``, then
    ``warp.optim.linear.cg`` with ``preconditioner(A, "diag")`` (and ``atol=0``: given ``tol`` alone, that
    cg also stops at an absolute residual of ``tol``, looser than tol ||b|| here, ||b|| ~ 1e-3). Assembly is
    timed apart from the solve: ``first_assembly_s`` builds the matrices from nothing; ``assembly_s`` is
    what a co-rotational step would pay each step (the stiffness re-integrated into the existing matrix
    through warp.fem's cached triplet map, ``construction="mapped"``, where this Warp has it, plus the mass
    and the projection).
(b) ``skfem+pyamg`` (CPU only): scikit-fem assembly (ElementVector(ElementHex1), intorder 2, the mass
    row-sum lumped), the free-DoF block as 3x3 BSR, pyamg ``smoothed_aggregation_solver`` with the six
    rigid-body modes as near-null space, solved by ``ml.solve(accel="cg")`` (pyamg's accelerated solve).
    ``assembly_s`` (scikit-fem), ``setup_s`` (the hierarchy) and ``solve_s`` apart.
(c) ``hexcut``: ``Simulation(model, boundary, bench_step.settings(precision, tol, 10000))``, one
    ``step()`` timed (its own ``wall_s``: rotations, forces, right-hand side, PCG), then ``rewind()`` so
    that every repeat solves the same system from the same warm start (zero). ``--preconditioner`` names
    the preconditioners to run; each value goes into the settings as ``preconditioner=`` when
    SolverSettings has that field, otherwise only ``jacobi`` (what the solver does without one) runs and
    the others are skipped with a message.

Every solver runs to a relative residual ||b - A x|| <= tol ||b|| (each by its own stopping rule:
warp.fem and pyamg check the recursive residual, hexcut the float64 true one), for each ``--tolerances``
(1e-4 and 1e-6). Per solver and tolerance: elements, DoFs, time per solve (median of ``--repeats``, at
least 3; warm-ups before: hexcut one step, warp.fem on CUDA one solve per CG functor (its graph capture),
on the CPU a two-iteration solve that loads its kernels; skfem+pyamg none), iterations, the true residual
of the answer in float64 (all with the float64 warp.fem matrix, assembled once and not timed), and the
error ||u - u_ref|| / ||u_ref|| of the displacement against u_ref, hexcut's float64 Jacobi-PCG at 1e-10
on the same step (checked against a sparse direct solve of the float64 matrix where the system is small
enough: ``reference_check``; the scikit-fem matrix against warp.fem's float64 one:
``matrix_vs_warp_fem_float64``).
steps_per_s = 1 / the time one step's linear system costs with a new matrix: assembly (+ set-up) +
solve for (a) and (b), the step's wall time for (c); warp.fem's set-up is building its diagonal
preconditioner, and ``matvec_s`` is one of its BSR products alone. Memory: CUDA, the device
memory the solver holds after its solve (mempool, its objects alive); CPU, the peak of the NumPy/SciPy
allocations for (b) (tracemalloc, one extra untimed run at the tightest tolerance) and none for (a)
and (c). Records go to ``--out`` (benchmarks/results.jsonl, name ``side_by_side``; ``session_device``:
the device of the run, which a CUDA run's skfem+pyamg records do not share), and a Markdown table is
printed. On the GPU machine without scikit-fem / pyamg, (b) is skipped with a message.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.bench_step import MATERIALS, boundary, settings, steak_block
from benchmarks.records import append_records, command_line, device_model, load_records, record

HERE = Path(__file__).resolve().parent

import warp as wp  # noqa: E402  (bench_step set WARP_CACHE_PATH first)
import warp.fem as fem  # noqa: E402

ERROR_MEASURE = "rel_l2_u_vs_float64_ref"
REFERENCE = "hexcut float64 Jacobi-PCG to 1e-10, same step"
SOLVERS = ("hexcut", "warp.fem", "skfem+pyamg")
DIRECT_CHECK_DOFS = 60_000  #: reference_check by a sparse direct solve up to this many DoFs


# ---------------------------------------------------------------------------------------------- problem
@dataclasses.dataclass
class Problem:
    n: int
    model: object
    boundary: object
    dt: float
    c_mass: float
    c_stiff: float
    lame: np.ndarray  #: (E, 2) lambda, mu per element
    density: np.ndarray  #: (E,)
    b: np.ndarray  #: (N, 3) float64 right-hand side dt f_ext(dt), zero on the clamped DoFs
    free: np.ndarray  #: (N, 3) 1 free / 0 clamped
    lattice: np.ndarray  #: (N, 3) int node lattice index (i, j, k)

    @property
    def elements(self) -> int:
        return int(self.model.mesh.n_elements)

    @property
    def dofs(self) -> int:
        return int(3 * self.model.mesh.n_nodes)

    def node_index(self, positions: np.ndarray) -> np.ndarray:
        """hexcut's node index of each of ``positions`` (another mesh's nodes of the same lattice)."""
        mesh = self.model.mesh
        h = mesh.reference_hex.max(axis=0) - mesh.reference_hex.min(axis=0)
        ijk = np.rint((np.asarray(positions, dtype=np.float64) - mesh.nodes.min(axis=0)) / h).astype(np.int64)
        dims = self.lattice.max(axis=0) + 1
        key = (self.lattice[:, 0] * dims[1] + self.lattice[:, 1]) * dims[2] + self.lattice[:, 2]
        order = np.argsort(key)
        want = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
        idx = order[np.searchsorted(key[order], want)]
        if not np.array_equal(key[idx], want):
            raise RuntimeError("the other mesh's nodes are not hexcut's lattice")
        return idx

    def element_index(self, centroids: np.ndarray) -> np.ndarray:
        """hexcut's element index of each cell centroid (the block is full: C order of the cells)."""
        mesh = self.model.mesh
        h = mesh.reference_hex.max(axis=0) - mesh.reference_hex.min(axis=0)
        ijk = np.floor((np.asarray(centroids, dtype=np.float64) - mesh.nodes.min(axis=0)) / h).astype(np.int64)
        n = self.n
        return (ijk[:, 0] * n + ijk[:, 1]) * n + ijk[:, 2]


def build_problem(n: int) -> Problem:
    model = steak_block(n)
    rb = boundary(model)
    s = settings("float64", 1e-10, 50000)
    mesh = model.mesh
    if mesh.n_elements != n**3 or np.any(mesh.scale != 1.0):
        raise RuntimeError("bench_step's block is expected to be a full uniform n^3 grid")
    E = np.array([m.E for m in MATERIALS])[mesh.material]
    nu = np.array([m.nu for m in MATERIALS])[mesh.material]
    lame = np.stack([E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))], axis=1)
    free = np.asarray(rb.free_mask, dtype=np.float64)
    if np.any(rb.target_patterns.values):
        raise RuntimeError("prescribed non-zero displacements: not this benchmark's problem")
    if not np.all((free == 0).all(axis=1) | (free == 1).all(axis=1)):
        raise RuntimeError("expected whole nodes clamped (all three components)")
    b = s.dt * rb.forces_at(s.dt) * free
    return Problem(
        n=n,
        model=model,
        boundary=rb,
        dt=s.dt,
        c_mass=1.0 + s.rayleigh_alpha * s.dt,
        c_stiff=s.rayleigh_beta * s.dt + s.dt**2,
        lame=lame,
        density=np.array([m.density for m in MATERIALS])[mesh.material],
        b=b,
        free=free,
        lattice=np.asarray(mesh.node_grid_index, dtype=np.int64),
    )


def relative_error(u: np.ndarray, u_ref: np.ndarray) -> float:
    return float(np.linalg.norm(u - u_ref) / np.linalg.norm(u_ref))


def synchronize(device) -> None:
    wp.synchronize_device(device)


def device_memory(device) -> int:
    return int(wp.get_mempool_used_mem_current(device)) if wp.get_device(device).is_cuda else 0


# ---------------------------------------------------------------------------------------------- hexcut
def has_setting(name: str) -> bool:
    from simulate.settings import SolverSettings

    return name in {f.name for f in dataclasses.fields(SolverSettings)}


def hexcut_settings(precision: str, tol: float, preconditioner: str):
    """bench_step's settings; ``preconditioner`` passed on where SolverSettings has the field, None where
    the value cannot be run (no such field and not the built-in Jacobi)."""
    s = settings(precision, tol, 10000)
    if has_setting("preconditioner"):
        return dataclasses.replace(s, preconditioner=preconditioner)
    return s if preconditioner == "jacobi" else None


def reference(prob: Problem, device: str) -> tuple[np.ndarray, int]:
    from simulate.simulation import Simulation

    s = settings("float64", 1e-10, 50000)
    if has_setting("preconditioner"):  # the established path: Jacobi, whatever the solver's default
        s = dataclasses.replace(s, preconditioner="jacobi")
    sim = Simulation(prob.model, prob.boundary, s, device=device)
    st = sim.step()
    if not getattr(st, "converged", True):
        raise RuntimeError(f"the float64 reference did not converge ({st.failure}, residual {st.residual:.1e})")
    return sim.displacement(), int(st.cg_iterations)


def run_hexcut(
    prob: Problem,
    device: str,
    precision: str,
    tol: float,
    repeats: int,
    preconditioner: str,
    u_ref: np.ndarray,
    residual_of,
) -> dict:
    from simulate.simulation import Simulation

    s = hexcut_settings(precision, tol, preconditioner)
    base = device_memory(device)
    t = time.perf_counter()
    sim = Simulation(prob.model, prob.boundary, s, device=device)
    synchronize(device)
    setup = time.perf_counter() - t
    sim.step()  # warm-up: kernels load
    sim.rewind()
    walls, its, res, conv = [], [], [], []
    for _ in range(repeats):
        st = sim.step()
        walls.append(st.wall_s)
        its.append(st.cg_iterations)
        res.append(st.residual)
        conv.append(bool(getattr(st, "converged", True)))
        u = sim.displacement()
        sim.rewind()
    step = float(np.median(walls))
    return dict(
        solver="hexcut",
        preconditioner=preconditioner,
        precision=precision,
        solve_s=step,
        solve_s_all=walls,
        assembly_s=0.0,
        first_assembly_s=None,
        setup_s=setup,
        step_s=step,
        iterations=float(np.median(its)),
        error=relative_error(u, u_ref),
        reported_residual=float(np.median(res)),
        true_residual=residual_of(u / prob.dt),
        converged=all(conv),
        peak_memory_bytes=(device_memory(device) - base) if wp.get_device(device).is_cuda else None,
        notes=list(getattr(sim, "notes", [])),
    )


# ---------------------------------------------------------------------------------------------- warp.fem
@fem.integrand
def elastic_form(s: fem.Sample, u: fem.Field, v: fem.Field, lame: fem.Field):
    """c_K (lambda tr(e_u) tr(e_v) + 2 mu e_u : e_v), lame = (c_K lambda, 2 c_K mu) per cell."""
    eu = fem.D(u, s)
    ev = fem.D(v, s)
    lm = lame(s)
    return lm[0] * wp.trace(eu) * wp.trace(ev) + lm[1] * wp.ddot(eu, ev)


@fem.integrand
def mass_form(s: fem.Sample, u: fem.Field, v: fem.Field, rho: fem.Field):
    """c_M density u . v, rho = c_M density per cell."""
    return rho(s) * wp.dot(u(s), v(s))


class WarpFemSystem:
    """The step's matrix on a warp.fem Grid3D, in hexcut's DoFs permuted to the grid's node order."""

    def __init__(self, prob: Problem, device: str, precision: str):
        self.fem = fem
        self.device = device
        f64 = precision == "float64"
        self.scalar = wp.float64 if f64 else wp.float32
        self.vec3 = wp.vec3d if f64 else wp.vec3f
        self.vec2 = wp.vec2d if f64 else wp.vec2f
        self.mat33 = wp.mat33d if f64 else wp.mat33f
        vec3_geo = wp.vec3d if f64 else wp.vec3f
        mesh = prob.model.mesh
        lo, hi = mesh.nodes.min(axis=0), mesh.nodes.max(axis=0)
        n = prob.n
        with wp.ScopedDevice(device):
            self.geo = fem.Grid3D(
                res=wp.vec3i(n, n, n),
                bounds_lo=vec3_geo(*lo),
                bounds_hi=vec3_geo(*hi),
                **({"scalar_type": wp.float64} if f64 else {}),
            )
            self.cells = fem.Cells(geometry=self.geo)
            self.u_space = fem.make_polynomial_space(self.geo, degree=1, dtype=self.vec3)
            lame_space = fem.make_polynomial_space(self.geo, degree=0, dtype=self.vec2)
            rho_space = fem.make_polynomial_space(self.geo, degree=0, dtype=self.scalar)
            # node and cell maps: grid order -> hexcut order
            self.node_map = prob.node_index(self.u_space.node_positions().numpy())
            centroids = (np.arange(n**3)[:, None] // np.array([n * n, n, 1]) % n + 0.5) * (hi - lo) / n + lo
            cell_map = prob.element_index(centroids)
            self.lame = lame_space.make_field()
            self.lame.dof_values = wp.array(
                np.stack([prob.c_stiff * prob.lame[cell_map, 0], 2.0 * prob.c_stiff * prob.lame[cell_map, 1]], axis=1),
                dtype=self.vec2,
            )
            self.rho = rho_space.make_field()
            self.rho.dof_values = wp.array(prob.c_mass * prob.density[cell_map], dtype=self.scalar)
            self.u_test = fem.make_test(space=self.u_space, domain=self.cells)
            self.u_trial = fem.make_trial(space=self.u_space, domain=self.cells)
            self.gauss = fem.RegularQuadrature(self.cells, order=2)
            self.corners = fem.RegularQuadrature(self.cells, order=1, family=fem.Polynomial.LOBATTO_GAUSS_LEGENDRE)
            fixed = prob.free[self.node_map, 0] == 0.0
            blocks = np.zeros((len(fixed), 3, 3))
            blocks[fixed] = np.eye(3)
            self.projector_blocks = wp.array(blocks, dtype=self.mat33)
            self.b_host = prob.b[self.node_map]
            self.b = wp.array(self.b_host, dtype=self.vec3)
        self.K = None
        self.mapped = None  #: did the mapped re-assembly work (None: not tried)

    def _stiffness(self, output=None, bsr_options=None):
        return self.fem.integrate(
            elastic_form,
            quadrature=self.gauss,
            fields={"u": self.u_trial, "v": self.u_test, "lame": self.lame},
            output_dtype=self.scalar,
            output=output,
            bsr_options=bsr_options,
            device=self.device,
        )

    def _mass(self):
        return self.fem.integrate(
            mass_form,
            quadrature=self.corners,
            fields={"u": self.u_trial, "v": self.u_test, "rho": self.rho},
            output_dtype=self.scalar,
            device=self.device,
        )

    def assemble(self):
        """(A, b) from nothing: stiffness, mass, their sum, the Dirichlet projection."""
        import warp.sparse as sp

        with wp.ScopedDevice(self.device):
            A = self._stiffness()
            sp.bsr_axpy(self._mass(), A, alpha=1.0, beta=1.0)
            b = wp.array(self.b_host, dtype=self.vec3)
            self.fem.project_linear_system(A, b, sp.bsr_diag(self.projector_blocks), normalize_projector=False)
        return A, b

    def reassemble(self, state: dict):
        """What a co-rotational step pays for a new matrix of the same topology: the stiffness integrated
        into the existing matrix (warp.fem's cached triplet map where it works, else from nothing), the
        (constant) mass added, the projection. ``state`` keeps the matrices between calls."""
        import warp.sparse as sp

        with wp.ScopedDevice(self.device):
            if "M" not in state:
                state["M"] = self._mass()
                state["P"] = sp.bsr_diag(self.projector_blocks)
                try:
                    state["K"] = self._stiffness(bsr_options={"construction": "mapped", "capacity": "auto"})
                    self._stiffness(output=state["K"], bsr_options={"construction": "mapped", "capacity": "reuse"})
                    self.mapped = True
                except Exception as exc:  # an older Warp, or a form the mapped path refuses
                    print(
                        f"  warp.fem: mapped re-assembly unavailable ({type(exc).__name__}: {exc}); "
                        "assembly_s re-integrates from nothing",
                        file=sys.stderr,
                    )
                    self.mapped = False
            if self.mapped:
                K = self._stiffness(output=state["K"], bsr_options={"construction": "mapped", "capacity": "reuse"})
                A = sp.bsr_copy(K)
            else:
                A = self._stiffness()
            sp.bsr_axpy(state["M"], A, alpha=1.0, beta=1.0)
            b = wp.array(self.b_host, dtype=self.vec3)
            self.fem.project_linear_system(A, b, state["P"], normalize_projector=False)
        return A, b

    def to_hexcut(self, x: np.ndarray) -> np.ndarray:
        out = np.zeros((len(self.node_map), 3))
        out[self.node_map] = x
        return out

    def from_hexcut(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[self.node_map]


def bsr_to_scipy(A):
    import scipy.sparse as ss

    nnz = int(A.nnz_sync()) if hasattr(A, "nnz_sync") else int(A.nnz)
    values = A.values.numpy()[:nnz].astype(np.float64)
    return ss.bsr_matrix((values, A.columns.numpy()[:nnz], A.offsets.numpy()[: A.nrow + 1]), shape=A.shape).tocsr()


def run_warp_fem(
    prob: Problem, device: str, precision: str, tols, repeats: int, u_ref: np.ndarray, residual_of
) -> list[dict]:
    import warp.sparse as sp
    from warp.optim.linear import cg, preconditioner

    base = device_memory(device)
    cuda = wp.get_device(device).is_cuda
    system = WarpFemSystem(prob, device, precision)
    system.assemble()  # warm-up: the integration kernels compile / load
    first = []
    for _ in range(repeats):
        synchronize(device)
        t = time.perf_counter()
        A, b = system.assemble()
        synchronize(device)
        first.append(time.perf_counter() - t)
    state: dict = {}
    system.reassemble(state)  # warm-up (and the map)
    again = []
    for _ in range(repeats):
        synchronize(device)
        t = time.perf_counter()
        A, b = system.reassemble(state)
        synchronize(device)
        again.append(time.perf_counter() - t)
    x, y = wp.zeros_like(b), wp.zeros_like(b)
    sp.bsr_mv(A, b, y)
    mv = []
    for _ in range(10):
        synchronize(device)
        t = time.perf_counter()
        sp.bsr_mv(A, b, y)
        synchronize(device)
        mv.append(time.perf_counter() - t)
    check_every = 10 if cuda else 1
    warm = 1 if cuda else 0  # CUDA: the first solve of each functor captures its graph and is not timed
    if not cuda:  # load the solver's kernels with a throwaway two-iteration solve
        cg(A, b, x, tol=tols[0], atol=0.0, maxiter=2, M=preconditioner(A, "diag"), check_every=check_every)
    # the diagonal preconditioner: built once per matrix (timed apart, as its set-up), then kept, so that
    # the solver's CUDA graph, captured on its first call, keeps seeing the same arrays
    precond = []
    for _ in range(repeats):
        synchronize(device)
        t = time.perf_counter()
        M = preconditioner(A, "diag")
        synchronize(device)
        precond.append(time.perf_counter() - t)
    rows = []
    for tol in tols:
        solver = None
        times, its, res = [], [], []
        for i in range(repeats + warm):
            x.zero_()
            synchronize(device)
            t = time.perf_counter()
            if solver is None:
                # atol=0: warp's cg takes atol = tol when only tol is given, i.e. it stops at
                # ||r|| <= max(tol ||b||, tol): absolute for ||b|| < 1 (here ||b|| ~ 1e-3: far too early)
                solver = cg(A, b, x, tol=tol, atol=0.0, maxiter=20000, M=M, check_every=check_every, run=False)
            out = solver()
            synchronize(device)
            dt_solve = time.perf_counter() - t
            if i >= warm:
                times.append(dt_solve)
                its.append(int(out[0].numpy()[0]) if isinstance(out[0], wp.array) else int(out[0]))
                r = out[1]
                res.append(float(np.sqrt(r.numpy()[0])) if isinstance(r, wp.array) else float(r))
        dv = system.to_hexcut(x.numpy().astype(np.float64))
        b_norm = float(np.linalg.norm(prob.b))
        solve = float(np.median(times))
        assembly = float(np.median(again))
        true_res = residual_of(dv)
        rows.append(
            dict(
                solver="warp.fem",
                preconditioner="diag",
                precision=precision,
                solve_s=solve,
                solve_s_all=times,
                assembly_s=assembly,
                first_assembly_s=float(np.median(first)),
                setup_s=float(np.median(precond)),
                step_s=assembly + float(np.median(precond)) + solve,
                iterations=float(np.median(its)),
                error=relative_error(prob.dt * dv, u_ref),
                reported_residual=float(np.median(res)) / b_norm,
                true_residual=true_res,
                converged=true_res <= tol,
                peak_memory_bytes=(device_memory(device) - base) if cuda else None,
                check_every=check_every,
                mapped_reassembly=system.mapped,
                matrix_blocks=int(A.nnz),
                matvec_s=float(np.median(mv)),
                notes=[],
            )
        )
        del solver
    del A, b, x, y, state
    return rows


class ResidualCheck:
    """||b - A dv|| / ||b|| in float64 with the float64 warp.fem matrix (hexcut's DoFs), assembled once."""

    def __init__(self, prob: Problem, device: str):
        import warp.sparse as sp

        self.prob = prob
        self.system = WarpFemSystem(prob, device, "float64")
        self.A, _ = self.system.assemble()
        self.sp = sp
        self.device = device
        self._scipy = None

    def __call__(self, dv: np.ndarray) -> float:
        sysm = self.system
        x = wp.array(sysm.from_hexcut(dv * self.prob.free), dtype=wp.vec3d, device=self.device)
        y = wp.zeros_like(x)
        self.sp.bsr_mv(self.A, x, y)
        r = sysm.b_host - y.numpy()
        return float(np.linalg.norm(r) / np.linalg.norm(sysm.b_host))

    def direct(self) -> np.ndarray:
        """dv by a sparse direct solve of the float64 matrix (small systems only)."""
        from scipy.sparse.linalg import spsolve

        A = bsr_to_scipy(self.A)
        x = spsolve(A.tocsc(), self.system.b_host.ravel())
        return self.system.to_hexcut(x.reshape(-1, 3))

    def matrix_difference(self, other_A, free: np.ndarray) -> float:
        """max |A - other| / max |A| over the free DoFs, for another solver's matrix in hexcut's DoF order."""
        A = bsr_to_scipy(self.A)
        perm = (3 * self.system.node_map[:, None] + np.arange(3)).ravel()  # grid DoF -> hexcut DoF
        inv = np.empty_like(perm)
        inv[perm] = np.arange(len(perm))
        A_h = A[inv][:, inv][free][:, free]
        return float(abs(A_h - other_A[free][:, free]).max() / abs(A_h).max())


# ---------------------------------------------------------------------------------------------- skfem + pyamg
def rigid_body_modes(x: np.ndarray) -> np.ndarray:
    """(3N, 6) translations and rotations about the centroid at the nodes x (N, 3), DoFs interleaved."""
    c = x - x.mean(axis=0)
    B = np.zeros((len(x), 3, 6))
    B[:, 0, 0] = B[:, 1, 1] = B[:, 2, 2] = 1.0
    B[:, 0, 3], B[:, 1, 3] = -c[:, 1], c[:, 0]
    B[:, 1, 4], B[:, 2, 4] = -c[:, 2], c[:, 1]
    B[:, 0, 5], B[:, 2, 5] = c[:, 2], -c[:, 0]
    return B.reshape(-1, 6)


def skfem_system(prob: Problem):
    """(A_free as 3x3 BSR, b_free, free DoFs in hexcut's interleaved numbering, full A in hexcut's
    numbering): scikit-fem assembly of c_K K + c_M lumped M."""
    import scipy.sparse as ss
    import skfem
    from skfem.helpers import ddot, dot, sym_grad, trace

    mesh = prob.model.mesh
    h = mesh.reference_hex.max(axis=0) - mesh.reference_hex.min(axis=0)
    lo = mesh.nodes.min(axis=0)
    axes = [lo[i] + h[i] * np.arange(prob.n + 1) for i in range(3)]
    m = skfem.MeshHex.init_tensor(*axes)
    basis = skfem.Basis(m, skfem.ElementVector(skfem.ElementHex1()), intorder=2)
    elem = prob.element_index(m.p[:, m.t].mean(axis=1).T)
    nqp = basis.X.shape[-1]
    lam = np.repeat(prob.lame[elem, 0][:, None], nqp, axis=1)
    mu = np.repeat(prob.lame[elem, 1][:, None], nqp, axis=1)
    rho = np.repeat(prob.density[elem][:, None], nqp, axis=1)

    @skfem.BilinearForm
    def elastic(u, v, w):
        eu, ev = sym_grad(u), sym_grad(v)
        return w["lam"] * trace(eu) * trace(ev) + 2.0 * w["mu"] * ddot(eu, ev)

    @skfem.BilinearForm
    def mass(u, v, w):
        return w["rho"] * dot(u, v)

    K = elastic.assemble(basis, lam=lam, mu=mu)
    lumped = np.asarray(mass.assemble(basis, rho=rho).sum(axis=1)).ravel()
    A = (prob.c_stiff * K + ss.diags(prob.c_mass * lumped)).tocsr()
    # skfem DoF -> hexcut DoF
    node = prob.node_index(m.p.T)
    sk_to_hex = np.empty(A.shape[0], dtype=np.int64)
    sk_to_hex[basis.nodal_dofs.T.ravel()] = (3 * node[:, None] + np.arange(3)).ravel()
    P = ss.csr_matrix((np.ones(A.shape[0]), (sk_to_hex, np.arange(A.shape[0]))), shape=A.shape)
    A_h = (P @ A @ P.T).tocsr()  # hexcut's interleaved DoF order
    free = np.flatnonzero(prob.free.ravel() > 0)
    A_free = A_h[free][:, free].tobsr(blocksize=(3, 3))
    return A_free, prob.b.ravel()[free], free, A_h


def run_pyamg(prob: Problem, tols, repeats: int, u_ref: np.ndarray, residual_of) -> list[dict]:
    import tracemalloc

    import pyamg

    def assemble():
        return skfem_system(prob)

    def setup(A_free, free):
        B = rigid_body_modes(prob.model.mesh.nodes[free[::3] // 3])
        return pyamg.smoothed_aggregation_solver(A_free, B=B, symmetry="symmetric")

    t_asm, t_setup = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        A_free, b_free, free, A_h = assemble()
        t_asm.append(time.perf_counter() - t)
        t = time.perf_counter()
        ml = setup(A_free, free)
        t_setup.append(time.perf_counter() - t)
    # host memory: NumPy/SciPy allocations of one untimed assembly, set-up and solve at the tightest tolerance
    tracemalloc.start()
    A2, b2, f2, _ = assemble()
    setup(A2, f2).solve(b2, x0=np.zeros_like(b2), tol=min(tols), maxiter=2000, accel="cg")
    peak = int(tracemalloc.get_traced_memory()[1])
    tracemalloc.stop()
    del A2, b2, f2
    rows = []
    for tol in tols:
        times, its = [], []
        for _ in range(repeats):
            residuals: list = []
            t = time.perf_counter()
            x = ml.solve(b_free, x0=np.zeros_like(b_free), tol=tol, maxiter=2000, accel="cg", residuals=residuals)
            times.append(time.perf_counter() - t)
            its.append(len(residuals) - 1)
        dv = np.zeros(prob.dofs)
        dv[free] = x
        dv = dv.reshape(-1, 3)
        solve, asm, stp = float(np.median(times)), float(np.median(t_asm)), float(np.median(t_setup))
        true_res = residual_of(dv)
        rows.append(
            dict(
                solver="skfem+pyamg",
                preconditioner="sa",
                precision="float64",
                solve_s=solve,
                solve_s_all=times,
                assembly_s=asm,
                first_assembly_s=asm,
                setup_s=stp,
                step_s=asm + stp + solve,
                iterations=float(np.median(its)),
                error=relative_error(prob.dt * dv, u_ref),
                reported_residual=float(residuals[-1] / np.linalg.norm(b_free)) if residuals else None,
                true_residual=true_res,
                converged=true_res <= tol,
                peak_memory_bytes=peak,
                levels=len(ml.levels),
                operator_complexity=float(ml.operator_complexity()),
                grid_complexity=float(ml.grid_complexity()),
                notes=[],
            )
        )
    rows[0]["_matrix"] = A_h, free  # for the matrix check (dropped before recording)
    return rows


# ---------------------------------------------------------------------------------------------- report
def markdown(recs: list[dict]) -> str:
    head = (
        "| solver | n | elements | DoFs | tol | assembly s | set-up s | solve s | step s | iterations "
        "| true residual | error vs float64 |"
    )
    lines = [head, "|" + " --- |" * 2 + " ---: |" * 10]

    def f(x, fmt):
        return "-" if x is None else format(x, fmt)

    for r in recs:
        label = r["solver"] + (f" ({r['preconditioner']}, {r['precision']})")
        matrix_free = r["solver"] == "hexcut"  # nothing assembled; its set-up_s is the Simulation, once
        asm = None if matrix_free else r["assembly_s"]
        setup = None if matrix_free else r["setup_s"]
        lines.append(
            f"| {label} | {r['n']} | {r['elements']:,} | {r['dofs']:,} | {r['tolerance']:.0e} "
            f"| {f(asm, '.3g')} | {f(setup, '.3g')} | {f(r['solve_s'], '.3g')} "
            f"| {f(r['step_s'], '.3g')} | {f(r['iterations'], '.0f')} | {f(r['true_residual'], '.1e')} "
            f"| {f(r['error'], '.1e')} |"
        )
    return "\n".join(lines)


def plot(recs: list[dict], path: Path) -> None:
    """Time per step against error, one panel per size, newest record per (device, solver, n, tol)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def run_of(r):  # the panel: the run's device (a CUDA run's skfem+pyamg rows ran on its host CPU)
        return r.get("session_device", r["device_name"])

    newest = {}
    for r in recs:
        newest[(run_of(r), r["solver"], r["preconditioner"], r["precision"], r["n"], r["tolerance"])] = r
    recs = list(newest.values())
    devices = sorted({run_of(r) for r in recs})
    sizes = sorted({r["n"] for r in recs})
    size = (4.6 * len(sizes) + 2.6, 4.0 * len(devices))
    fig, axes = plt.subplots(len(devices), len(sizes), figsize=size, squeeze=False)
    markers = {"hexcut": "o", "warp.fem": "s", "skfem+pyamg": "^"}
    for i, dev in enumerate(devices):
        for j, n in enumerate(sizes):
            ax = axes[i][j]
            rs = [r for r in recs if run_of(r) == dev and r["n"] == n]
            for key in sorted({(r["solver"], r["preconditioner"], r["precision"]) for r in rs}):
                pts = sorted(
                    (r for r in rs if (r["solver"], r["preconditioner"], r["precision"]) == key),
                    key=lambda r: r["tolerance"],
                )
                x = [max(r["error"], 1e-16) for r in pts]
                where = " on the host CPU" if pts[0]["device_name"] != dev else ""
                (line,) = ax.loglog(
                    x,
                    [r["step_s"] for r in pts],
                    marker=markers.get(key[0], "x"),
                    ls="-",
                    label=f"{key[0]} ({key[1]}, {key[2]}){where}: step",
                )
                ax.loglog(
                    x,
                    [r["solve_s"] for r in pts],
                    marker=markers.get(key[0], "x"),
                    ls=":",
                    mfc="none",
                    color=line.get_color(),
                    label=f"{key[0]}: solve only",
                )
                for r, xi in zip(pts, x, strict=True):
                    ax.annotate(
                        f"{r['tolerance']:.0e}",
                        (xi, r["step_s"]),
                        fontsize=6,
                        xytext=(3, 3),
                        textcoords="offset points",
                    )
            # Pareto front of the step times: no other point is both faster and more accurate
            pts = sorted((max(r["error"], 1e-16), r["step_s"]) for r in rs)
            front, best = [], np.inf
            for e, t in pts:
                if t < best:
                    front.append((e, t))
                    best = t
            if front:
                ax.plot(*zip(*front, strict=True), color="grey", lw=3, alpha=0.25, zorder=0, label="Pareto front")
            el = rs[0]["elements"] if rs else n**3
            ax.set_title((f"{dev}: " if len(devices) > 1 else "") + f"n = {n} ({el:,} elements)", fontsize=9)
            ax.set_xlabel("||u - u_ref|| / ||u_ref|| (u_ref: float64, 1e-10)", fontsize=8)
            ax.set_ylabel("seconds per implicit step (solid) / solve (dotted)", fontsize=8)
            if j == len(sizes) - 1:
                ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.suptitle("one implicit step of the heterogeneous block: " + ", ".join(devices), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------- main
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--n", type=int, nargs="+", default=[8, 16], help="grid sizes (n^3 elements)")
    p.add_argument("--tolerances", type=float, nargs="+", default=[1e-4, 1e-6])
    p.add_argument("--repeats", type=int, default=3, help="timed runs per solver (median; at least 3)")
    p.add_argument("--solvers", nargs="+", default=list(SOLVERS), choices=SOLVERS)
    p.add_argument(
        "--precision",
        default="float32",
        choices=("float32", "float64"),
        help="hexcut's and warp.fem's precision (skfem+pyamg is float64)",
    )
    p.add_argument(
        "--warp-fem-precision",
        nargs="+",
        default=None,
        choices=("float32", "float64"),
        help="warp.fem's precision(s) (default: --precision)",
    )
    p.add_argument(
        "--preconditioner",
        nargs="+",
        default=["jacobi"],
        help="hexcut preconditioners (SolverSettings.preconditioner where it exists)",
    )
    p.add_argument("--out", type=Path, default=HERE / "results.jsonl")
    p.add_argument("--plot", action="store_true", help="only draw --png from the side_by_side records in --out")
    p.add_argument("--png", type=Path, default=HERE / "side_by_side.png")
    args = p.parse_args(argv)
    if args.plot:
        recs = [r for r in load_records(args.out) if r["name"] == "side_by_side"]
        if not recs:
            print(f"bench_side_by_side: no side_by_side records in {args.out}", file=sys.stderr)
            return 2
        plot(recs, args.png)
        print(f"bench_side_by_side: {args.png}")
        return 0
    if args.repeats < 3:
        p.error("--repeats: at least 3")
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    if args.device == "cuda" and not wp.is_cuda_available():
        print("bench_side_by_side: no CUDA device here", file=sys.stderr)
        return 2
    device = "cuda:0" if args.device == "cuda" else "cpu"
    command = command_line("benchmarks.bench_side_by_side", argv)
    session_device = device_model(device)  #: the device of the run (skfem+pyamg records: its host CPU)
    solvers = list(args.solvers)
    if "skfem+pyamg" in solvers:
        try:
            import pyamg  # noqa: F401
            import skfem  # noqa: F401
        except ImportError as exc:
            print(f"bench_side_by_side: skfem+pyamg skipped ({exc})", file=sys.stderr)
            solvers.remove("skfem+pyamg")
    precs = []
    for name in args.preconditioner:
        if hexcut_settings(args.precision, 1e-6, name) is None:
            print(
                f"bench_side_by_side: hexcut preconditioner '{name}' skipped: SolverSettings has no "
                "'preconditioner' field in this code (only its built-in Jacobi runs)",
                file=sys.stderr,
            )
        else:
            precs.append(name)
    print(
        f"bench_side_by_side: {device} ({device_model(device)}), solvers {solvers}, tolerances {args.tolerances}",
        flush=True,
    )
    all_recs = []
    for n in args.n:
        t0 = time.perf_counter()
        prob = build_problem(n)
        u_ref, ref_its = reference(prob, device)
        check = ResidualCheck(prob, device)
        ref_check = None
        if prob.dofs <= DIRECT_CHECK_DOFS:
            ref_check = relative_error(prob.dt * check.direct(), u_ref)
        print(
            f"n = {n}: {prob.elements:,} elements, {prob.dofs:,} DoFs; reference {ref_its} float64 PCG "
            f"iterations, {f'{ref_check:.1e} from a direct solve' if ref_check is not None else 'no direct check'}",
            flush=True,
        )
        rows = []
        if "hexcut" in solvers:
            for name in precs:
                for tol in args.tolerances:
                    rows.append(
                        {
                            **run_hexcut(prob, device, args.precision, tol, args.repeats, name, u_ref, check),
                            "tolerance": tol,
                        }
                    )
        if "warp.fem" in solvers:
            for precision in args.warp_fem_precision or [args.precision]:
                for r, tol in zip(
                    run_warp_fem(prob, device, precision, args.tolerances, args.repeats, u_ref, check),
                    args.tolerances,
                    strict=True,
                ):
                    rows.append({**r, "tolerance": tol})
        if "skfem+pyamg" in solvers:
            if device != "cpu":
                print("  skfem+pyamg runs on the CPU (its numbers are host times beside a CUDA run)", flush=True)
            got = run_pyamg(prob, args.tolerances, args.repeats, u_ref, check)
            A_sk, free = got[0].pop("_matrix")
            diff = check.matrix_difference(A_sk, free) if prob.dofs <= DIRECT_CHECK_DOFS else None
            for r, tol in zip(got, args.tolerances, strict=True):
                rows.append({**r, "tolerance": tol, "matrix_vs_warp_fem_float64": diff})
        recs = []
        for r in rows:
            r = dict(r)
            on = "cpu" if r["solver"] == "skfem+pyamg" else device
            recs.append(
                record(
                    "side_by_side",
                    device=on,
                    elements=prob.elements,
                    dofs=prob.dofs,
                    steps_per_s=1.0 / r["step_s"],
                    iterations=r.pop("iterations"),
                    error=r.pop("error"),
                    error_measure=ERROR_MEASURE,
                    peak_memory_bytes=r.pop("peak_memory_bytes"),
                    command=command,
                    n=n,
                    **r,
                    reference=REFERENCE,
                    reference_iterations=ref_its,
                    reference_check=ref_check,
                    repeats=args.repeats,
                    session_device=session_device,
                )
            )
        append_records(args.out, recs)
        all_recs.extend(recs)
        print(markdown(recs), flush=True)
        print(f"n = {n}: {time.perf_counter() - t0:.1f} s", flush=True)
        del check
    print("\n" + markdown(all_recs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
