"""Correctness on a CUDA device before timing it: the same checks the CPU tests make, against NumPy/CPU.

    python -m benchmarks.gpu_check       # exits 1 if any check fails

1. element forces and rotations on cuda vs the NumPy reference (float32 and float64, random large motion);
2. the tiled float64 inner product vs NumPy on a size that is not a multiple of the block;
3. a static cantilever solved on cuda vs a SciPy sparse direct solve of the assembled system (float64);
4. the constant-strain patch test on an octree mesh with hanging nodes, on cuda (float64);
5. a cut's state grown, its cycle spliced and its node incidence moved on the device, entry for entry against NumPy
   and the ones made anew; the displaced element centres against NumPy;
6. the smoothers' Lanczos estimate with its steps read on the device against its NumPy twin, and a row splice laid
   out on the device against the host's (the same bits);
7. a cutting run with each recorded cycle nested in the PCG's graphs as a child graph against the same run with the
   cycle's launches recorded again there (the same bits), and a cycle captured without a first run whose kernel's
   module was never loaded (the capture falls back to a first run; the result is the cycle's);
8. a PCG's solve with its blocks replayed as graphs against the same solve with them launched one by one (the
   same bits).

References are NumPy/SciPy, not Warp's CPU backend (the staged GPU wheel may lack its CPU compiler).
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


def check_static_solve(device, preconditioner: str = "multigrid") -> float:
    from scipy.sparse import coo_matrix
    from scipy.sparse.linalg import spsolve

    model = block((20, 4, 4), (0.01, 0.01, 0.01))
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),),
                            tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, -1e4)),))
    rb = resolve(model.mesh, bc, model.lumped_mass())
    s = SolverSettings(analysis="static", corotational=False, dt=1.0, steps=1, tolerance=1e-12,
                       max_iterations=5000, precision="float64", preconditioner=preconditioner)
    sim = Simulation(model, rb, s, device=device)
    sim.step()
    u = sim.displacement()
    m = model.mesh
    Ke = model.reference_stiffness()[0].transpose(0, 2, 1, 3).reshape(24, 24)
    dofs = (3 * m.hexes[:, :, None] + np.arange(3)).reshape(len(m.hexes), 24)
    K = coo_matrix((np.broadcast_to(Ke, (len(m.hexes), 24, 24)).reshape(-1),
                    (np.repeat(dofs, 24, axis=1).reshape(-1), np.tile(dofs, (1, 24)).reshape(-1))),
                   shape=(3 * m.n_nodes,) * 2).tocsr()
    free = np.flatnonzero(rb.free_mask.reshape(-1) > 0)
    f = rb.force_patterns.combined(np.ones(len(rb.force_patterns))).reshape(-1)
    ref = np.zeros(3 * m.n_nodes)
    ref[free] = spsolve(K[free][:, free].tocsc(), f[free])
    ref = ref.reshape(-1, 3)
    return float(np.linalg.norm(u - ref) / np.linalg.norm(ref))


def check_octree_patch(device, rng) -> float:
    from simulate.boundary import prescribed_on_hull
    from simulate.octree import octree_hex_mesh

    mat = np.zeros((16, 16, 16), np.int32)
    mat[:4, :4, :4] = 1
    om = octree_hex_mesh(mat, mat + 1, np.array([0.01, 0.007, 0.013]), np.zeros(3), np.eye(3), 2)
    mats = (Material("a", 1, 1e6, 0.3, 1000.0), Material("b", 2, 1e6, 0.3, 1000.0))
    model = Model(om.mesh, mats, constraints=om.constraints)
    A = rng.normal(scale=1e-3, size=(3, 3))
    exact = model.mesh.nodes @ A.T
    bc = prescribed_on_hull(model.mesh, exact)
    s = SolverSettings(analysis="static", corotational=False, dt=1.0, steps=1, tolerance=1e-13,
                       max_iterations=20000, precision="float64")
    sim = Simulation(model, bc, s, device=device)
    sim.step()
    return float(np.max(np.abs(sim.displacement() - exact)) / np.max(np.abs(exact)))


def check_repeatable(device) -> float:
    """Two identical multigrid runs of the dynamic steak block (float32, 3 steps): how far apart they end
    (0.0 means bit-identical: the element products gather per node and the inner products reduce in a fixed
    order, so no float atomics decide the order of a sum)."""
    from benchmarks.bench_step import boundary, settings, steak_block

    model = steak_block(24)
    rb = boundary(model)
    runs = []
    for _ in range(2):
        sim = Simulation(model, rb, settings("float32", 1e-6, 10000, "multigrid"), device=device)
        for _ in range(3):
            sim.step()
        runs.append(sim.displacement())
    diff = float(np.max(np.abs(runs[0] - runs[1])) / np.max(np.abs(runs[0])))
    print(f"gpu_check: repeat runs bit-identical: {bool(np.array_equal(runs[0], runs[1]))} "
          f"(differing entries {int(np.sum(runs[0] != runs[1]))} of {runs[0].size})")
    return diff


def check_state_grown(device, rng) -> float:
    """DeviceState.grown on the device (Warp's indexed copy): every grown entry is its parent's, exactly (the
    count of entries that differ from NumPy's gather)."""
    from simulate.state import DeviceState

    n, e = 5000, 3000
    state = DeviceState(device, n, e)
    u, w = rng.standard_normal((n, 3)), rng.standard_normal(e)
    state.add("u", "node", wp.vec3d, u, on_growth="inherit")
    state.add("w", "element", wp.float64, w, on_growth="inherit")
    node_parent = np.concatenate([np.arange(n), rng.integers(0, n, 700)])
    element_parent = np.concatenate([np.arange(e), rng.integers(0, e, 50)])
    grown = state.grown(node_parent, element_parent)
    return float(np.sum(grown["u"].numpy() != u[node_parent]) + np.sum(grown["w"].numpy() != w[element_parent]))


def check_centres(device, rng) -> float:
    """The displaced element centres of a cut's search made on the device (kernels.elastic.element_centres)
    against simulate.cutting.element_centres on the host: the count of entries that differ (0: bit for bit)."""
    from simulate.cutting import element_centres as host_centres
    from simulate.kernels.elastic import element_centres

    model = block((20, 12, 9))
    mesh = model.mesh
    u = rng.standard_normal((mesh.n_nodes, 3)) * 1e-3
    out = wp.empty(mesh.n_elements, dtype=wp.vec3d, device=device)
    element_centres(wp.array(mesh.nodes, dtype=wp.vec3d, device=device), wp.array(u, dtype=wp.vec3d, device=device),
                    wp.array(mesh.hexes.astype(np.int32), dtype=wp.int32, device=device), out)
    return float(np.sum(out.numpy() != host_centres(mesh, u)))


def check_incidence_after_cut(device) -> float:
    """NodeIncidence.after_cut (its rows spliced on the device) against the incidence made anew of the cut mesh: the
    count of entries that differ."""
    from benchmarks.bench_cut import layered_block, square_blade
    from simulate import cutting
    from simulate.kernels.elastic import NodeIncidence

    n = 16
    model = layered_block(n)
    found = cutting.find_cut(model.mesh, square_blade(n, 60))
    cloning = cutting.clone_nodes(model.mesh.hexes, model.mesh.n_nodes, found)
    cut = cutting.cut_model(model, cloning)
    moved = NodeIncidence.after_cut(NodeIncidence(model.mesh.hexes, model.mesh.n_nodes, device), cut.mesh.hexes,
                                    cloning.node_parent)
    fresh = NodeIncidence(cut.mesh.hexes, cut.mesh.n_nodes, device)
    return float(np.sum(moved.offsets_np != fresh.offsets_np) + np.sum(moved.corners_np != fresh.corners_np))


def check_cycle_splice(device) -> float:
    """A cut's cycle spliced from the cycle before on the device (simulate.preconditioner, simulate.kernels.
    sparse_rows) against the cycle made anew from the same patched hierarchy: the count of differing array entries
    over every coarse level's BSR operator, block-Jacobi inverse and transfer, and of the V-cycles' outputs."""
    from benchmarks.bench_cut import layered_block, square_blade
    from simulate import cutting
    from simulate.hierarchy_patch import patch_hierarchy
    from simulate.multigrid import build_hierarchy
    from simulate.preconditioner import MultigridPreconditioner

    class Identity:  # the fine level stands aside: the comparison is of the coarse levels
        def __init__(self, n):
            self.inv_diag = wp.full(n, wp.vec3f(1.0, 1.0, 1.0), dtype=wp.vec3f, device=device)

        def apply(self, x, out):
            wp.copy(out, x)

    def arguments(m):
        mask = np.ones((m.mesh.n_nodes, 3))
        mask[m.mesh.nodes[:, 0] < 1e-9] = 0.0
        return (m.mesh.node_grid_index, m.mesh.hexes, m.mesh.material, m.mesh.scale, m.reference_stiffness(),
                m.lumped_mass(), mask, None, 1.0, 1e-6)

    def cycle(h, previous=None):
        ident = Identity(h.prolongations[0].shape[0] // 3)
        return MultigridPreconditioner(h, ident, ident, wp.float32, device, fine_lam_max=1.0, previous=previous)

    n = 16
    model = layered_block(n)
    h = build_hierarchy(*arguments(model), coarsest_nodes=60)
    found = cutting.find_cut(model.mesh, square_blade(n, 60))
    cloning = cutting.clone_nodes(model.mesh.hexes, model.mesh.n_nodes, found)
    cut = cutting.cut_model(model, cloning)
    patched = patch_hierarchy(h, cloning.node_parent, *arguments(cut), coarsest_nodes=60)
    spliced, fresh = cycle(patched, previous=cycle(h)), cycle(patched)
    if not any(spliced.spliced_levels):
        raise RuntimeError("no level was spliced")
    differ = 0
    for a, b in zip(spliced.levels[1:], fresh.levels[1:], strict=True):
        A, B = a.operator.matrix, b.operator.matrix
        for x, y in ((A.offsets, B.offsets), (A.columns[:A.nnz], B.columns[:B.nnz]),
                     (A.values[:A.nnz], B.values[:B.nnz]), (a.block_jacobi.blocks, b.block_jacobi.blocks)):
            x, y = x.numpy(), y.numpy()
            differ += x.size if x.shape != y.shape else int(np.sum(x != y))
    r = wp.array(np.random.default_rng(1).standard_normal((cut.mesh.n_nodes, 3)), dtype=wp.vec3f, device=device)
    z1, z2 = wp.zeros_like(r), wp.zeros_like(r)
    spliced.apply(r, z1)
    fresh.apply(r, z2)
    return float(differ + np.sum(z1.numpy() != z2.numpy()))


def _lanczos_problem(device, scalar):
    """A random SPD matrix of 3x3 blocks (700 nodes) as the smoothers see a level: (A, its point-Jacobi inverse
    diagonal d, n, vec3, the device operator, point Jacobi, block Jacobi) in ``scalar``."""
    from scipy import sparse

    from simulate.kernels.pcg import JacobiPreconditioner
    from simulate.preconditioner import BlockJacobi, SparseOperator

    n = 700
    M = sparse.random(3 * n, 3 * n, density=0.004, random_state=4)
    A = (M @ M.T + sparse.eye(3 * n) * 3.0).tocsr()
    d = 1.0 / A.diagonal()
    np_dtype = np.float64 if scalar == wp.float64 else np.float32
    vec3 = wp.types.vector(3, scalar)
    point = JacobiPreconditioner(wp.array(d.reshape(n, 3).astype(np_dtype), dtype=vec3, device=device))
    return A, d, n, vec3, SparseOperator(A, np_dtype, device), point, BlockJacobi(A, np_dtype, device)


def check_lanczos_on_device(device, scalar) -> float:
    """The smoothers' Lanczos estimate on the device, its steps' ratios read there (preconditioner.lanczos_estimate)
    against its NumPy twin from the same start (spectrum.host_lanczos_estimate, the same CG loop): the largest
    relative difference over point and block Jacobi."""
    from simulate.preconditioner import lanczos_estimate
    from simulate.spectrum import host_lanczos_estimate

    rng = np.random.default_rng(11)
    A, d, n, vec3, operator, point, blocks = _lanczos_problem(device, scalar)
    B = blocks.inverse_np
    worst = 0.0
    for diagonal, host_inverse in ((point, lambda r: d * r),
                                   (blocks, lambda r: np.einsum("nij,nj->ni", B, r.reshape(-1, 3)).reshape(-1))):
        start = rng.standard_normal(3 * n)
        on_device = lanczos_estimate(operator, diagonal, n, vec3, device, start=start)
        host = host_lanczos_estimate(A, host_inverse, start)
        worst = max(worst, abs(on_device - host) / abs(host))
    return worst


def check_lanczos_replayed(device) -> float:
    """The Lanczos estimate with its steps replayed from one captured step (preconditioner.replayed_steps) against
    the same steps launched one by one: the count of estimates (fp64 and fp32, point and block Jacobi, 20 and 40
    steps) whose bits differ."""
    from simulate.preconditioner import lanczos_estimate

    differ = 0
    for scalar in (wp.float64, wp.float32):
        _, _, n, vec3, operator, point, blocks = _lanczos_problem(device, scalar)
        for diagonal in (point, blocks):
            for steps in (20, 40):
                one_by_one = lanczos_estimate(operator, diagonal, n, vec3, device, seed=4, steps=steps, replay=False)
                replayed = lanczos_estimate(operator, diagonal, n, vec3, device, seed=4, steps=steps)
                differ += int(one_by_one != replayed)
    return float(differ)


def check_nested_cycles(device) -> float:
    """A dynamic co-rotational cutting run (layered block, float32 multigrid, a cut at step 2 of 4) with each
    recorded V-cycle nested in the PCG's iteration graphs as a child graph (simulate.preconditioner.run_as_graph)
    against the same run with the cycle's launches recorded again inside them: the count of displacement entries
    whose bits differ. Also fails where no cycle was nested (the check would compare a path with itself)."""
    import simulate.preconditioner as preconditioner
    from benchmarks.bench_cut import layered_block, square_blade
    from benchmarks.bench_step import settings
    from simulate.boundary import Gravity
    from simulate.cut_stepper import CuttingStepper

    n, dt = 12, 1.0 / 60.0
    blade = square_blade(n, 60)
    conditions = BoundaryConditions(constraints=(Constraint(Selection(face="zmin")),),
                                    gravity=Gravity((0.0, 0.0, -9.81)))

    def sweep(t0, t1):  # the blade in the second step only
        return blade if t0 < 1.5 * dt <= t1 else np.zeros((0, 3, 3))

    nested, runs = [0], []
    capture_if = wp.capture_if

    def counted(*args, **kwargs):
        nested[0] += 1
        return capture_if(*args, **kwargs)

    try:
        for nest in (True, False):
            preconditioner.NESTED_CYCLES = nest
            wp.capture_if = counted
            run = CuttingStepper(layered_block(n), conditions, settings("float32", 1e-6, 2000), sweep,
                                 device=device)
            for _ in range(4):
                run.step()
            if not run.events:
                raise RuntimeError("the blade cut nothing")
            runs.append(run.simulation.displacement())
    finally:
        preconditioner.NESTED_CYCLES = True
        wp.capture_if = capture_if
    if not nested[0]:
        raise RuntimeError("no cycle was nested as a child graph")
    print(f"gpu_check: cycles nested as child graphs: {nested[0]}; runs bit-identical: "
          f"{bool(np.array_equal(runs[0], runs[1]))}")
    return float(np.sum(runs[0] != runs[1]))


def check_blocks_replayed_against_one_by_one(device) -> float:
    """A PCG (float64, block Jacobi, the 700-node SPD blocks) solving the same system twice from zero: once with
    its iteration blocks launched one by one (PCG._advance held to PCG._iterations here), once as it runs, the
    blocks recorded and replayed as graphs. The count of solution entries whose bits differ; fails where the
    first solve recorded a graph or the second none."""
    from simulate.kernels.pcg import PCG

    _, _, n, vec3, operator, _, blocks = _lanczos_problem(device, wp.float64)
    b = wp.array(np.random.default_rng(12).standard_normal((n, 3)), dtype=vec3, device=device)
    pcg, xs, graphs = PCG(n, wp.float64, device, check_every=4), [], []
    for one_by_one in (True, False):
        if one_by_one:
            pcg._advance = lambda apply, precond, x, count, first: pcg._iterations(apply, precond, x, count)
        else:
            del pcg._advance  # the class's own again
        x = wp.zeros(n, dtype=vec3, device=device)
        result = pcg.solve(operator.apply, blocks, b, x, 1e-10, 2000, x_is_zero=True)
        if not result.converged:
            raise RuntimeError(f"the solve stopped: {result.reason}")
        xs.append(x.numpy())
        graphs.append(sum(1 for g in pcg._graphs.values() if g))
    if graphs[0] or not graphs[1]:
        raise RuntimeError(f"graphs recorded after the solve one by one and the replayed one: {graphs}")
    print(f"gpu_check: PCG blocks replayed ({graphs[1]} graph) against one by one: bit-identical "
          f"{bool(np.array_equal(xs[0], xs[1]))}")
    return float(np.sum(xs[0] != xs[1]))


def check_capture_fallback(device) -> float:
    """run_as_graph on a cycle whose kind counts as run before but whose kernel's module was never loaded (a kernel
    of its own module): the count of output entries that differ from 2 r, then of a plain launch after it (the
    device still works)."""
    import simulate.preconditioner as preconditioner
    from simulate.captures import LOADED

    @wp.kernel(module="unique")
    def doubled(r: wp.array(dtype=wp.vec3f), z: wp.array(dtype=wp.vec3f)):
        i = wp.tid()
        z[i] = 2.0 * r[i]

    def cycle(r, z):
        wp.launch(doubled, dim=r.shape[0], inputs=[r, z], device=device)

    dev = wp.get_device(device)
    x = np.random.default_rng(3).standard_normal((1000, 3)).astype(np.float32)
    r = wp.array(x, dtype=wp.vec3f, device=dev)
    z = wp.zeros_like(r)
    LOADED.add(preconditioner._cycle_kind(dev, cycle, r, z))
    preconditioner.run_as_graph(dev, {}, cycle, r, z)
    differ = int(np.sum(z.numpy() != 2.0 * x))
    z2 = wp.zeros_like(r)
    cycle(r, z2)
    return float(differ + np.sum(z2.numpy() != 2.0 * x))


def check_splice_layout(device, rng) -> float:
    """A row splice laid out on the device (kernels.sparse_rows.spliced_matrix: sources and offsets by a prefix
    sum) against the host's splice of the same rows (row_patched.spliced_rows): the count of differing entries."""
    from scipy import sparse

    from simulate.kernels.sparse_rows import spliced_matrix
    from simulate.row_patched import spliced_rows

    n, m, grow = 20000, 9000, 300
    A = sparse.random(n, m, density=0.002, random_state=5, format="csr")
    rows = np.union1d(rng.choice(n, 900, replace=False), np.arange(n, n + grow))
    B = sparse.random(rows.size, m, density=0.004, random_state=6, format="csr")
    B.sort_indices()
    expected = spliced_rows(A, rows, B, shape=(n + grow, m))
    old = tuple(wp.array(np.asarray(a, t), dtype=w, device=device) for a, t, w in (
        (A.indptr, np.int32, wp.int32), (A.indices, np.int32, wp.int32), (A.data, np.float64, wp.float64)))
    offsets, columns, values = spliced_matrix(old, n + grow, rows, (B.indptr, B.indices, B.data))
    return float(np.sum(offsets.numpy() != expected.indptr) + np.sum(columns.numpy() != expected.indices)
                 + np.sum(values.numpy() != expected.data))


def main() -> int:
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    if not wp.is_cuda_available():
        print("gpu_check: no CUDA device", file=sys.stderr)
        return 2
    device = "cuda:0"
    rng = np.random.default_rng(7)
    checks = {
        "forces float64 vs numpy": (lambda: check_forces(device, wp.float64, rng), 1e-10),
        "forces float32 vs numpy": (lambda: check_forces(device, wp.float32, rng), 2e-4),
        "tiled dot vs numpy": (lambda: check_dot(device, rng), 1e-6),
        "static cantilever cuda vs scipy (fp64, MG)": (lambda: check_static_solve(device), 1e-8),
        "static cantilever cuda vs scipy (fp64, Jac)": (lambda: check_static_solve(device, "jacobi"), 1e-8),
        "two multigrid runs agree (fp32, 1e-6)": (lambda: check_repeatable(device), 1e-5),
        "octree patch test, hanging nodes (fp64)": (lambda: check_octree_patch(device, rng), 1e-10),
        "state grown on the device (entries differ)": (lambda: check_state_grown(device, rng), 0.0),
        "cycle spliced at a cut (entries differ)": (lambda: check_cycle_splice(device), 0.0),
        "displaced centres on the device (differ)": (lambda: check_centres(device, rng), 0.0),
        "node incidence moved at a cut (differ)": (lambda: check_incidence_after_cut(device), 0.0),
        "Lanczos on the device vs NumPy (fp64)": (lambda: check_lanczos_on_device(device, wp.float64), 1e-10),
        "Lanczos on the device vs NumPy (fp32)": (lambda: check_lanczos_on_device(device, wp.float32), 1e-4),
        "row splice laid out on the device (differ)": (lambda: check_splice_layout(device, rng), 0.0),
        "Lanczos steps replayed as a graph (differ)": (lambda: check_lanczos_replayed(device), 0.0),
        "cycles nested in the PCG graphs (differ)": (lambda: check_nested_cycles(device), 0.0),
        "cycle captured, module unloaded (differ)": (lambda: check_capture_fallback(device), 0.0),
        "PCG blocks replayed vs one by one (differ)": (lambda: check_blocks_replayed_against_one_by_one(device), 0.0),
    }
    ok = True
    for name, (run, tol) in checks.items():
        try:
            err = run()
        except Exception as exc:  # report every check, not just the first that breaks
            print(f"gpu_check: {name:42s} ERROR {type(exc).__name__}: {str(exc).splitlines()[0][:120]}")
            ok = False
            continue
        good = np.isfinite(err) and err <= tol
        ok &= good
        print(f"gpu_check: {name:42s} {'rel err' if tol else 'count'} {err:.2e} (tol {tol:.0e}) "
              f"{'ok' if good else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
