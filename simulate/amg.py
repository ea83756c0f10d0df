"""The algebraic option (``solver.preconditioner: amg``): pyamg smoothed aggregation with the rigid-body
near-null space, set up on the host, applied on the Warp device as a symmetric V-cycle.

Set-up (:func:`build_amg_hierarchy`, host, NumPy/SciPy/pyamg): the fine operator of the rest state,
P (c_mass M + c_stiff C^T K C) P + (I - P) (P the independent-DoF mask: prescribed and hanging DoFs are
decoupled unit rows, C the hanging-node interpolation), is assembled with 3x3 blocks and handed to
``pyamg.smoothed_aggregation_solver`` with the six rigid-body modes of the rest node positions (three
translations, three rotations about the centroid) as near-null space, zero on the DoFs the solve does not
solve for; pyamg's prolongations P_l and Galerkin operators A_l = P_l^T A_(l-1) P_l are kept, nothing
else. Six modes give six DoFs per aggregate: the coarse vectors are ``vector(6)`` arrays (flat in memory)
and the coarse matrices warp.sparse BSR with 6x6 blocks (3x6 from the fine level).

The cycle (:class:`AmgPreconditioner`, ``apply(r, z)``): the fine level stays matrix-free (the caller's
operator and Jacobi diagonal, the Chebyshev smoother of simulate.preconditioner), the coarse levels are
Chebyshev-smoothed with their 6x6 block-Jacobi inverse (simulate.kernels.smoothing), the coarsest is a dense
inverse (Cholesky, on the DoFs pyamg kept) applied in float64. Restriction is P^T stored as its own BSR
matrix (a row gather, not warp.sparse's atomic transposed product), and pre- and post-smoothing are the same
Chebyshev polynomial, so the cycle is symmetric positive definite and CG stays valid with it
(tests/test_amg.py checks it).

Co-rotation: the rest-state hierarchy is used as is whatever the element rotations (unlike the geometric
cycle's level-1 node rotations): the fine smoother sees the current operator, the coarse correction the rest
one. The cycle is still a fixed SPD preconditioner within every solve (CG stays valid); its quality drops
under large rotations.

simulate/ imports pyamg only inside :func:`build_amg_hierarchy` (the GPU machine has none; the cycle
itself needs only Warp).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import warp as wp
import warp.sparse as wps
from scipy import sparse
from scipy.sparse import linalg as splinalg

from simulate.kernels import smoothing as amgk
from simulate.kernels import multigrid as mgk
from simulate.multigrid import assemble_elements, dense_spd_inverse, symmetric_pinv
from simulate.preconditioner import CHEBYSHEV_DEGREE, ChebyshevSmoother, lanczos_estimate, run_as_graph

__all__ = ["AmgHierarchy", "AmgPreconditioner", "assemble_operator", "bsr_blocks", "build_amg_hierarchy",
           "rigid_body_modes"]

#: pyamg's smoothed-aggregation settings: its defaults but max_coarse (CG iterations at tolerance 1e-10, CPU).
#: Strength threshold theta 0 / 0.08 / 0.25: 32 / 28 / 42 on the 16x8x8 stiff layer, 26 / 26 / 62 on the octree,
#: 29 / 29 / 175 on the 32x32x1 plate of tests/test_amg.py, 20 / 20 / - on the 32x16x16 layer, whose level 1 has
#: 120 nonzeros per row at 0 and 274 at 0.08. Prolongation smoothing: two Jacobi steps or pyamg's "energy" cut
#: the 16x8x8 layer's 32 to 30 with twice the nonzeros in P and A_1; a third fine Chebyshev step to 25 for 1.4x
#: the fine products per iteration: neither pays
MAX_COARSE = 500  #: stop coarsening at this many aggregates (pyamg counts block rows: 6 DoFs each; a dense inverse)
MAX_LEVELS = 10
STRENGTH = ("symmetric", {"theta": 0.0})
SMOOTH = ("jacobi", {"omega": 4.0 / 3.0})
#: Chebyshev degree on the coarse levels but the coarsest (the fine level's is simulate.preconditioner's, 2). On the
#: 48x24x24 stiff-layer beam (3 levels: 30,625 nodes, 1,296 and 49 aggregates) CG took 44 / 38 / 34 iterations
#: static, 34 / 29 / 27 dynamic, at degree 2 / 4 / 8; on bench_step's 24^3 block (15,625 nodes, 648 and 27
#: aggregates) 18 / 15 / 14 per step at both 4 and 8, a cycle 25-26 ms at 4 and 34-60 ms at 8 (the shared 2-core
#: CPU, where Warp runs a kernel on one thread and the coarse products are a fair share of the cycle)
COARSE_DEGREE = 4
#: a coarsest level above this many DoFs (coarsening stalled) would make a dense inverse too large
_DENSE_LIMIT = 6000
#: elements per chunk of the host assembly (each chunk holds 576 doubles per element at once)
_CHUNK = 100_000


def rigid_body_modes(nodes: np.ndarray, dof_mask: np.ndarray | None = None) -> np.ndarray:
    """(3N, 6) near-null space: translations x, y, z and rotations about x, y, z through the centroid (lengths
    scaled by the body's extent), DoFs interleaved (x, y, z per node), zero where ``dof_mask`` (N, 3) is 0."""
    X = np.asarray(nodes, np.float64)
    c = X - X.mean(axis=0)
    c /= max(float(np.abs(c).max(initial=0.0)), 1e-300)
    B = np.zeros((X.shape[0], 3, 6))
    for d in range(3):
        B[:, d, d] = 1.0
    x, y, z = c[:, 0], c[:, 1], c[:, 2]
    B[:, 1, 3], B[:, 2, 3] = -z, y  # about x: (0, -z, y)
    B[:, 0, 4], B[:, 2, 4] = z, -x  # about y: (z, 0, -x)
    B[:, 0, 5], B[:, 1, 5] = -y, x  # about z: (-y, x, 0)
    if dof_mask is not None:
        B *= np.asarray(dof_mask, np.float64)[:, :, None]
    return B.reshape(-1, 6)


def assemble_operator(hexes: np.ndarray, material: np.ndarray, scale: np.ndarray, K_elem: np.ndarray,
                      mass: np.ndarray, dof_mask: np.ndarray, constraints_matrix, c_mass: float,
                      c_stiff: float) -> sparse.csr_matrix:
    """The fine operator P (c_mass M + c_stiff C^T K C) P + (I - P), (3N, 3N), as the matrix-free product
    applies it at rest (R = I).

    ``K_elem`` (M, 8, 8, 3, 3) reference stiffness per material (element e's is scale_e K[m_e]); ``mass`` (N,)
    the lumped masses as the fine operator has them (hanging masses on their masters); ``dof_mask`` (N, 3): 1 on
    the DoFs the solve solves for; ``constraints_matrix`` (N, N) the hanging-node interpolation, or None."""
    hexes = np.asarray(hexes, np.int64)
    n = int(np.asarray(mass).shape[0])
    K = sparse.csr_matrix((3 * n, 3 * n))
    for start in range(0, hexes.shape[0], _CHUNK):
        sl = slice(start, start + _CHUNK)
        blocks = K_elem[material[sl]] * np.asarray(scale[sl], np.float64)[:, None, None, None, None]
        K = K + assemble_elements(hexes[sl], blocks, n)
    if constraints_matrix is not None:
        C3 = sparse.kron(sparse.csr_matrix(constraints_matrix), sparse.identity(3), format="csr")
        K = C3.T @ K @ C3
    A = c_stiff * K
    if c_mass:
        A = A + c_mass * sparse.diags(np.repeat(np.asarray(mass, np.float64), 3))
    m = np.asarray(dof_mask, np.float64).reshape(-1)
    A = sparse.diags(m) @ A @ sparse.diags(m) + sparse.diags(1.0 - m)
    A = A.tocsr()
    A.eliminate_zeros()
    return A


@dataclass(frozen=True, eq=False)
class AmgHierarchy:
    """pyamg's levels below the (matrix-free) fine one.

    ``prolongations[l]`` maps level l+1 to level l (level 0 the fine one, 3 DoFs per node; below, ``width``
    DoFs per aggregate), BSR with (3, width) then (width, width) blocks; ``operators[l]`` is level l+1's
    Galerkin operator (BSR, (width, width) blocks). The coarsest is factorised by the consumer."""

    prolongations: tuple[sparse.bsr_matrix, ...]
    operators: tuple[sparse.bsr_matrix, ...]
    width: int = 6
    fine_mask: np.ndarray | None = None
    settings: dict = field(default_factory=dict)  #: the pyamg parameters it was built with
    setup_s: float = 0.0  #: host time of the set-up (assembly and pyamg)

    @property
    def n_levels(self) -> int:
        """Levels including the fine one."""
        return len(self.operators) + 1

    def level_nodes(self) -> list[int]:
        """Fine nodes, then aggregates (blocks of ``width`` DoFs) per coarse level."""
        return [self.prolongations[0].shape[0] // 3] + [A.shape[0] // self.width for A in self.operators]


def build_amg_hierarchy(nodes: np.ndarray, hexes: np.ndarray, material: np.ndarray, scale: np.ndarray,
                        K_elem: np.ndarray, mass: np.ndarray, dof_mask: np.ndarray, constraints_matrix,
                        c_mass: float, c_stiff: float, max_coarse: int = MAX_COARSE, max_levels: int = MAX_LEVELS,
                        strength=STRENGTH, smooth=SMOOTH, aggregate="standard") -> AmgHierarchy:
    """Smoothed aggregation (pyamg) of the rest-state fine operator (:func:`assemble_operator`) with the
    rigid-body near-null space (:func:`rigid_body_modes`). Arguments as simulate.multigrid.build_hierarchy's,
    plus the rest node positions; the rest go to ``pyamg.smoothed_aggregation_solver``."""
    try:
        import pyamg
    except ImportError as e:  # the GPU machine has no pyamg
        raise RuntimeError("solver.preconditioner: amg needs pyamg, which is not installed here "
                           "(pip install pyamg, or use multigrid)") from e
    t0 = time.perf_counter()
    mask = np.asarray(dof_mask, np.float64)
    A = assemble_operator(hexes, material, scale, K_elem, mass, mask, constraints_matrix, c_mass, c_stiff)
    B = rigid_body_modes(nodes, mask)
    A_bsr = sparse.bsr_matrix(A, blocksize=(3, 3))

    def solver(max_coarse, max_levels):
        return pyamg.smoothed_aggregation_solver(
            A_bsr, B=B, symmetry="symmetric", strength=strength, aggregate=aggregate, smooth=smooth,
            max_coarse=max_coarse, max_levels=max_levels, keep=False, coarse_solver="pinv")

    # pyamg estimates rho(D^-1 A) for the prolongation smoothing from np.random's global state: seed it (and put
    # the caller's state back) so that every build of one problem is the same hierarchy (a resumed run the
    # uninterrupted one)
    state = np.random.get_state()  # noqa: NPY002 (pyamg draws from the legacy global state)
    try:
        np.random.seed(0)  # noqa: NPY002 (pyamg draws from the legacy global state)
        ml = solver(max_coarse, max_levels)
        if len(ml.levels) < 2:  # a body of at most max_coarse nodes: one coarse level all the same
            np.random.seed(0)  # noqa: NPY002 (pyamg draws from the legacy global state)
            ml = solver(1, 2)
    finally:
        np.random.set_state(state)  # noqa: NPY002 (pyamg draws from the legacy global state)
    width = B.shape[1]
    prolongations, operators = [], []
    for i, level in enumerate(ml.levels[:-1]):
        P = sparse.csr_matrix(level.P)
        if i == 0:  # nothing onto the DoFs the fine solve does not solve for (pyamg's rows there are zero already)
            P = (sparse.diags(mask.reshape(-1)) @ P).tocsr()
        P.eliminate_zeros()
        prolongations.append(sparse.bsr_matrix(P, blocksize=(3 if i == 0 else width, width)))
        Ac = sparse.csr_matrix(ml.levels[i + 1].A)
        Ac = 0.5 * (Ac + Ac.T)
        operators.append(sparse.bsr_matrix(Ac, blocksize=(width, width)))
    if not operators:
        raise RuntimeError(f"amg: pyamg made no coarse level of {A.shape[0]} DoFs (max_coarse {max_coarse})")
    if operators[-1].shape[0] > _DENSE_LIMIT:
        raise RuntimeError(f"amg: the coarsest level kept {operators[-1].shape[0]} DoFs (coarsening stalled); "
                           f"its dense inverse would be too large")
    settings = dict(max_coarse=max_coarse, max_levels=max_levels, strength=strength, smooth=smooth,
                    aggregate=aggregate, modes=width)
    return AmgHierarchy(tuple(prolongations), tuple(operators), width, mask, settings, time.perf_counter() - t0)


# ----------------------------------------------------------------------------------------------- the device
def bsr_blocks(A: sparse.spmatrix, blocksize: tuple[int, int], dtype, device) -> wps.BsrMatrix:
    """A scipy matrix as a warp.sparse BSR matrix of ``blocksize`` blocks in ``dtype``."""
    B = sparse.bsr_matrix(A, blocksize=blocksize)
    B.sort_indices()
    scalar = wp.dtype_from_numpy(np.dtype(dtype))
    block = wp.types.matrix(blocksize, scalar)
    nrow, ncol = B.shape[0] // blocksize[0], B.shape[1] // blocksize[1]
    M = wps.bsr_zeros(nrow, ncol, block_type=block, device=device)
    rows = np.repeat(np.arange(nrow, dtype=np.int32), np.diff(B.indptr))
    wps.bsr_set_from_triplets(M, wp.array(rows, dtype=wp.int32, device=device),
                              wp.array(B.indices.astype(np.int32), dtype=wp.int32, device=device),
                              wp.array(np.ascontiguousarray(B.data, dtype=dtype), dtype=block, device=device))
    return M




def _block_diagonal(A: sparse.bsr_matrix, width: int) -> np.ndarray:
    """(n, width, width) diagonal blocks of A."""
    n = A.shape[0] // width
    D = np.zeros((n, width, width))
    coo = sparse.coo_matrix(A)
    same = (coo.row // width) == (coo.col // width)
    np.add.at(D, (coo.row[same] // width, coo.row[same] % width, coo.col[same] % width), coo.data[same])
    return D


def _lambda_max(A: sparse.spmatrix, block_inverse: np.ndarray) -> float:
    """Largest eigenvalue of B^-1 A (B the block diagonal, ``block_inverse`` its pseudo-inverse), by Lanczos on
    the symmetric B^-1/2 A B^-1/2."""
    w, V = np.linalg.eigh(block_inverse)
    half = (V * np.sqrt(np.maximum(w, 0.0))[:, None, :]) @ np.swapaxes(V, -1, -2)  # B^-1/2 (pseudo)
    H = _block_diag_csr(half)
    S = (H @ sparse.csr_matrix(A) @ H).tocsr()
    if S.shape[0] <= 64:
        return float(np.linalg.eigvalsh(S.toarray()).max())
    try:
        lam = splinalg.eigsh(S, k=1, which="LA", tol=1e-4, return_eigenvectors=False, maxiter=2000,
                             v0=np.ones(S.shape[0]))
        return float(lam[0])
    except splinalg.ArpackNoConvergence as e:  # the estimate so far, with a margin
        return 1.05 * float(np.max(e.eigenvalues)) if len(e.eigenvalues) else float(abs(S).sum(axis=1).max())


def _block_diag_csr(blocks: np.ndarray) -> sparse.csr_matrix:
    n, k = blocks.shape[0], blocks.shape[1]
    rows = (np.arange(n)[:, None, None] * k + np.arange(k)[None, :, None] + np.zeros((1, 1, k), np.int64)).reshape(-1)
    cols = (np.arange(n)[:, None, None] * k + np.arange(k)[None, None, :] + np.zeros((1, k, 1), np.int64)).reshape(-1)
    return sparse.csr_matrix((blocks.reshape(-1), (rows, cols)), shape=(n * k, n * k))


class _CoarseOperator:
    """``apply(x, out)``: out = A x, A a warp.sparse BSR matrix of (width, width) blocks."""

    def __init__(self, A: sparse.bsr_matrix, width: int, dtype, device):
        self.matrix = bsr_blocks(A, (width, width), dtype, device)

    def apply(self, x: wp.array, out: wp.array) -> None:
        wps.bsr_mv(self.matrix, x, out, alpha=1.0, beta=0.0)


class _CoarseChebyshev(ChebyshevSmoother):
    """simulate.preconditioner's Chebyshev smoother on ``vector(width)`` arrays (its coefficients and steps,
    the launches of simulate.kernels.smoothing)."""

    def smooth(self, b: wp.array, x: wp.array, x_is_zero: bool) -> None:
        op = self.operator
        if not x_is_zero:
            op.apply(x, self.t)
        amgk.chebyshev_first(b, self.t, x_is_zero, self.dinv, 1.0 / self.theta, self.r, self.d, x)
        for c_d, c_z in self._coefficients:
            op.apply(self.d, self.t)
            amgk.chebyshev_next(self.t, self.dinv, c_d, c_z, self.r, self.d, x)


class _Level:
    def __init__(self, operator, smoother, n: int, vec, device):
        self.operator, self.smoother, self.n = operator, smoother, n
        self.b, self.x, self.r = (wp.zeros(n, dtype=vec, device=device) for _ in range(3))


class AmgPreconditioner:
    """``apply(r, z)``: one V-cycle of the AMG hierarchy for A z = r, A the fine operator (matrix-free).

    ``fine_diagonal``: a preconditioner object giving the fine level's Jacobi inverse (``inv_diag``, refreshed
    by its owner); ``fine_lam_max``: the caller's estimate of the fine spectrum, so that cycles made at different
    moments of a run are the same cycle. ``coarse_smoother``: "block" (6x6 block Jacobi, the default) or
    "point" (the diagonal). The coarse levels are the rest state's whatever the rotations
    (:meth:`update_rotations` is a no-op, kept for the simulation's interface)."""

    def __init__(self, hierarchy: AmgHierarchy, fine_operator, fine_diagonal, scalar, device,
                 degree: int = CHEBYSHEV_DEGREE, seed: int = 0, fine_lam_max: float | None = None,
                 coarse_smoother: str = "block", coarse_degree: int = COARSE_DEGREE):
        if coarse_smoother not in ("block", "point"):
            raise ValueError(f"AmgPreconditioner: coarse_smoother must be 'block' or 'point', got {coarse_smoother!r}")
        self.device = device = wp.get_device(device)
        self.scalar = scalar
        self.np_dtype = np_dtype = np.float32 if scalar == wp.float32 else np.float64
        self.hierarchy = hierarchy
        width = self.width = hierarchy.width
        vec3 = wp.types.vector(3, scalar)
        vec = wp.types.vector(width, scalar)
        mat = wp.types.matrix((width, width), scalar)
        n_fine = hierarchy.prolongations[0].shape[0] // 3
        lam = fine_lam_max if fine_lam_max is not None else lanczos_estimate(
            fine_operator, fine_diagonal, n_fine, vec3, device, seed)
        fine = _Level(fine_operator, ChebyshevSmoother(fine_operator, fine_diagonal.inv_diag, n_fine, vec3, device,
                                                       lam, degree), n_fine, vec3, device)
        self.levels = [fine]
        self.prolong, self.restrict = [], []
        for i, (P, A) in enumerate(zip(hierarchy.prolongations, hierarchy.operators, strict=True)):
            rows = 3 if i == 0 else width
            self.prolong.append(bsr_blocks(P, (rows, width), np_dtype, device))
            self.restrict.append(bsr_blocks(sparse.csr_matrix(P).T, (width, rows), np_dtype, device))
            n = A.shape[0] // width
            level = _Level(_CoarseOperator(A, width, np_dtype, device), None, n, vec, device)
            self.levels.append(level)
        for level, A in zip(self.levels[1:-1], hierarchy.operators[:-1], strict=True):
            D = _block_diagonal(A, width)
            if coarse_smoother == "block":
                inverse = symmetric_pinv(D)
                dinv = wp.array(inverse.astype(np_dtype), dtype=mat, device=device)
            else:
                d = np.einsum("nii->ni", D)
                inverse = np.zeros_like(D)
                idx = np.arange(width)
                inverse[:, idx, idx] = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 0.0)
                dinv = wp.array(np.einsum("nii->ni", inverse).astype(np_dtype), dtype=vec, device=device)
            level.smoother = _CoarseChebyshev(level.operator, dinv, level.n, vec, device,
                                              _lambda_max(A, inverse), coarse_degree)
        coarsest = self.levels[-1]
        inverse = dense_spd_inverse(hierarchy.operators[-1].toarray())
        # applied as a dense BSR matrix in float64 (warp.sparse's tiled product spreads each row over a block)
        self._coarse_inverse = bsr_blocks(sparse.csr_matrix(inverse), (width, width), np.float64, device)
        vecd = wp.types.vector(width, wp.float64)
        self._coarse64 = (wp.zeros(coarsest.n, dtype=vecd, device=device),
                          wp.zeros(coarsest.n, dtype=vecd, device=device))
        self._graphs: dict = {}

    @property
    def n_levels(self) -> int:
        return len(self.levels)

    def update_rotations(self, R_elem: wp.array) -> None:
        """No-op: the coarse levels stay the rest state's (a fixed SPD preconditioner; see the module)."""

    def apply(self, r: wp.array, z: wp.array) -> None:
        """z = V-cycle(r) (replayed as a CUDA graph where it can be: simulate.preconditioner.run_as_graph)."""
        run_as_graph(self.device, self._graphs, self._cycle_fine, r, z)

    def _cycle_fine(self, r: wp.array, z: wp.array) -> None:
        fine = self.levels[0]
        fine.smoother.smooth(r, z, x_is_zero=True)
        fine.operator.apply(z, fine.r)
        mgk.subtract(r, fine.r, fine.r)
        lv1 = self.levels[1]
        wps.bsr_mv(self.restrict[0], fine.r, lv1.b, alpha=1.0, beta=0.0)
        self._cycle(1)
        wps.bsr_mv(self.prolong[0], lv1.x, z, alpha=1.0, beta=1.0)
        fine.smoother.smooth(r, z, x_is_zero=False)

    def _cycle(self, i: int) -> None:
        """levels[i].x <- V-cycle approximation of A_i^-1 levels[i].b."""
        level = self.levels[i]
        if i == len(self.levels) - 1:
            self._coarsest(level)
            return
        level.smoother.smooth(level.b, level.x, x_is_zero=True)
        level.operator.apply(level.x, level.r)
        amgk.subtract(level.b, level.r, level.r)
        nxt = self.levels[i + 1]
        wps.bsr_mv(self.restrict[i], level.r, nxt.b, alpha=1.0, beta=0.0)
        self._cycle(i + 1)
        wps.bsr_mv(self.prolong[i], nxt.x, level.x, alpha=1.0, beta=1.0)
        level.smoother.smooth(level.b, level.x, x_is_zero=False)

    def _coarsest(self, level: _Level) -> None:
        if self.scalar == wp.float64:
            wps.bsr_mv(self._coarse_inverse, level.b, level.x, alpha=1.0, beta=0.0)
            return
        b64, x64 = self._coarse64
        amgk.to_float64(level.b, b64)
        wps.bsr_mv(self._coarse_inverse, b64, x64, alpha=1.0, beta=0.0)
        amgk.from_float64(x64, level.x)
