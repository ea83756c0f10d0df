"""The algebraic option (simulate.amg): the assembled rest-state operator is the matrix-free one, the rigid-body
modes are its near-null space, the cycle is symmetric positive definite (Dirichlet DoFs, hanging nodes), CG with
it reaches Jacobi's solution in far fewer iterations at contrast 1e4, it is measured against the geometric
multigrid on a one-voxel plate, and a simulation with it gives Jacobi's answer. Needs pyamg (CPU tests)."""

import sys

import numpy as np
import pytest
import warp as wp
from scipy import sparse

from simulate import multigrid as mg
from simulate.amg import AmgPreconditioner, assemble_operator, build_amg_hierarchy, rigid_body_modes
from simulate.boundary import LoadCurve, NodalPatterns, ResolvedBoundary
from simulate.kernels import smoothing as amgk
from simulate.kernels.pcg import PCG, JacobiPreconditioner
from simulate.operator import ElementData, WarpedStiffnessOperator
from simulate.preconditioner import MultigridPreconditioner
from simulate.settings import SolverSettings
from simulate.simulation import Simulation

pytest.importorskip("pyamg")



# the model builders of the geometric multigrid's tests
from tests.test_multigrid import _fixed_xmin, _layer_labels, _octree_model, _voxel_model  # noqa: E402



def _inputs(model, mask, c_mass, c_stiff):
    mesh = model.mesh
    C = model.constraints.matrix(mesh.n_nodes) if model.constraints.count else None
    mass = model.constraints.matrix(mesh.n_nodes).T @ model.lumped_mass()
    return (mesh.hexes, mesh.material, mesh.scale, model.reference_stiffness(), mass, mask, C, c_mass, c_stiff)


class _Problem:
    """The fine operator on the CPU, its Jacobi diagonal, the AMG cycle and (on request) the geometric one."""

    def __init__(self, model, mask, c_mass=0.0, c_stiff=1.0, scalar=wp.float64, geometric=False, **amg):
        mesh = model.mesh
        dev = "cpu"
        inputs = _inputs(model, mask, c_mass, c_stiff)
        self.data = ElementData(scalar, dev, wp.array(mesh.hexes.astype(np.int32), dtype=wp.int32, device=dev),
                                wp.array(mesh.material.astype(np.int32), dtype=wp.int32, device=dev), mesh.scale,
                                model.reference_stiffness(), inputs[4], model.constraints, c_mass, c_stiff)
        self.mask = self.data.vec3(mask)
        self.A = WarpedStiffnessOperator(self.data, self.mask)
        self.inv = self.data.vec3(np.ones((mesh.n_nodes, 3)))
        self.data.jacobi_inverse(self.mask, self.inv)
        self.jacobi = JacobiPreconditioner(self.inv)
        self.hierarchy = build_amg_hierarchy(mesh.nodes, *inputs, **amg)
        self.amg = AmgPreconditioner(self.hierarchy, self.A, self.jacobi, scalar, dev)
        if geometric:
            h = mg.build_hierarchy(mesh.node_grid_index, mesh.hexes, mesh.material, mesh.scale,
                                   model.reference_stiffness(), inputs[4], mask, inputs[6], c_mass, c_stiff)
            self.mg = MultigridPreconditioner(h, self.A, self.jacobi, scalar, dev)
            self.mg_levels = h.level_nodes()
        self.n = mesh.n_nodes
        self.scalar = scalar

    def cycle(self, r: np.ndarray) -> np.ndarray:
        z = self.data.vec3(np.zeros((self.n, 3)))
        self.amg.apply(self.data.vec3(r), z)
        return z.numpy().astype(np.float64)

    def solve(self, b: np.ndarray, preconditioner, tol=1e-8):
        x = self.data.vec3(np.zeros((self.n, 3)))
        res = PCG(self.n, self.scalar, "cpu").solve(self.A.apply, preconditioner, self.data.vec3(b), x, tol, 20000)
        return x.numpy(), res


# --------------------------------------------------------------------------------------------- the set-up
def test_rigid_body_modes_span_the_null_space_of_the_unconstrained_stiffness():
    model = _voxel_model(_layer_labels(4))
    mesh = model.mesh
    ones = np.ones((mesh.n_nodes, 3))
    K = assemble_operator(*_inputs(model, ones, 0.0, 1.0))
    B = rigid_body_modes(mesh.nodes)
    assert B.shape == (3 * mesh.n_nodes, 6)
    assert np.linalg.matrix_rank(B) == 6
    assert abs(K @ B).max() <= 1e-9 * abs(K).max() * abs(B).max()
    # masked: zero on the DoFs the solve does not solve for
    mask = _fixed_xmin(model)
    assert np.all(rigid_body_modes(mesh.nodes, mask)[mask.reshape(-1) == 0] == 0)


@pytest.mark.parametrize("case", ["voxel", "octree"])
def test_the_assembled_operator_is_the_matrix_free_one(case, rng):
    # P (c_mass M + c_stiff C^T K C) P + (I - P), hanging nodes and Dirichlet DoFs included
    model = _voxel_model(_layer_labels(4)) if case == "voxel" else _octree_model()
    mask = _fixed_xmin(model)
    mask[model.mesh.nodes[:, 1] < 1e-3, 2] = 0.0  # some DoFs of a node prescribed, not all
    data = ElementData(wp.float64, "cpu", wp.array(model.mesh.hexes.astype(np.int32), dtype=wp.int32, device="cpu"),
                       wp.array(model.mesh.material.astype(np.int32), dtype=wp.int32, device="cpu"), model.mesh.scale,
                       model.reference_stiffness(), _inputs(model, mask, 1.0, 1e-3)[4], model.constraints, 1.0, 1e-3)
    op = WarpedStiffnessOperator(data, data.vec3(mask))
    A = assemble_operator(*_inputs(model, mask, 1.0, 1e-3))
    assert abs(A - A.T).max() <= 1e-12 * abs(A).max()
    x = rng.standard_normal((model.mesh.n_nodes, 3))
    out = data.vec3(np.zeros_like(x))
    op.apply(data.vec3(x), out)
    assert np.allclose(A @ x.reshape(-1), out.numpy().reshape(-1), rtol=0, atol=1e-12 * abs(out.numpy()).max())


def test_the_hierarchy_has_six_dofs_per_aggregate_and_nothing_on_fixed_dofs():
    model = _octree_model()
    mask = _fixed_xmin(model)
    h = build_amg_hierarchy(model.mesh.nodes, *_inputs(model, mask, 0.0, 1.0), max_coarse=20)
    assert h.n_levels >= 3 and h.width == 6
    P0 = sparse.csr_matrix(h.prolongations[0])
    assert P0.shape == (3 * model.mesh.n_nodes, 6 * h.level_nodes()[1])
    assert np.all(abs(P0).sum(axis=1).A1[mask.reshape(-1) == 0] == 0)
    for A in h.operators:
        assert A.shape[0] % 6 == 0 and abs(A - A.T).max() <= 1e-12 * abs(A).max()


def test_two_builds_are_the_same_hierarchy():
    # pyamg draws its spectral-radius start vector from np.random: the build seeds it and restores the caller's state
    model = _voxel_model(_layer_labels(3))
    args = (model.mesh.nodes, *_inputs(model, _fixed_xmin(model), 0.0, 1.0))
    np.random.seed(5)  # noqa: NPY002 (pyamg draws from the legacy global state)
    before = np.random.get_state()[1].copy()  # noqa: NPY002 (pyamg draws from the legacy global state)
    a = build_amg_hierarchy(*args)
    assert np.array_equal(np.random.get_state()[1], before)  # noqa: NPY002 (pyamg draws from the legacy global state)
    np.random.rand(7)  # noqa: NPY002 (pyamg draws from the legacy global state)
    b = build_amg_hierarchy(*args)
    for x, y in zip(a.prolongations + a.operators, b.prolongations + b.operators, strict=True):
        assert (x != y).nnz == 0


def test_without_pyamg_the_build_says_so(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyamg", None)  # import pyamg raises ImportError
    model = _voxel_model(_layer_labels(2))
    with pytest.raises(RuntimeError, match="pyamg"):
        build_amg_hierarchy(model.mesh.nodes, *_inputs(model, _fixed_xmin(model), 0.0, 1.0))


def test_the_coarse_kernels_check_their_arrays():
    vec6 = wp.types.vector(6, wp.float64)
    a, b = wp.zeros(4, dtype=vec6, device="cpu"), wp.zeros(5, dtype=vec6, device="cpu")
    with pytest.raises(ValueError, match="entries"):
        amgk.subtract(a, b, a)
    with pytest.raises(ValueError, match="mixed"):
        amgk.subtract(a, wp.zeros(4, dtype=wp.types.vector(6, wp.float32), device="cpu"), a)
    with pytest.raises(ValueError, match="inverse diagonal"):
        amgk.chebyshev_first(a, a, True, wp.zeros(4, dtype=wp.vec3d, device="cpu"), 1.0, a, a, a)
    with pytest.raises(ValueError, match="float64"):
        amgk.to_float64(a, wp.zeros(4, dtype=wp.vec3d, device="cpu"))


# ---------------------------------------------------------------------------------------------- the cycle
@pytest.mark.parametrize("case", ["dirichlet", "hanging", "three_levels", "dynamic"])
def test_the_amg_cycle_is_symmetric_positive_definite(case, rng):
    if case == "dirichlet":  # the stiff one-voxel layer, clamped
        model = _voxel_model(_layer_labels(6))
        problem = _Problem(model, _fixed_xmin(model))
    elif case == "hanging":
        model = _octree_model()
        problem = _Problem(model, _fixed_xmin(model))
    elif case == "three_levels":  # coarse Chebyshev levels between the fine one and the dense coarsest
        model = _octree_model()
        problem = _Problem(model, _fixed_xmin(model), max_coarse=20)
        assert problem.amg.n_levels >= 3
    else:  # dynamic: mass + stiffness, nothing held
        model = _voxel_model(_layer_labels(6))
        problem = _Problem(model, np.ones((model.mesh.n_nodes, 3)), c_mass=1.0, c_stiff=1e-4)
    m = problem.mask.numpy()
    for _ in range(3):
        x, y = rng.standard_normal((2, problem.n, 3)) * m
        Mx, My = problem.cycle(x), problem.cycle(y)
        scale = np.linalg.norm(Mx) * np.linalg.norm(y)
        assert abs(np.sum(y * Mx) - np.sum(x * My)) <= 1e-10 * scale
        assert np.sum(x * Mx) > 0.0
        assert np.all(Mx[m == 0] == 0)  # nothing leaks onto prescribed or hanging DoFs


@pytest.mark.parametrize("case", ["layer", "hanging"])
def test_amg_cg_reaches_jacobis_solution_in_far_fewer_iterations(case, rng):
    # measured (this file, CPU, tol 1e-10): stiff one-voxel layer at contrast 1e4 (16x8x8, clamped) Jacobi 401 /
    # amg 32 iterations (12.5x; the geometric multigrid takes 19, 17 with smoothed prolongations); octree with
    # hanging nodes (contrast 1e4) Jacobi 491 / amg 26 (18.9x; geometric 20). Both: the fine level and one dense
    # coarsest (54 and 165 aggregates). pyamg's own host V-cycle (symmetric block Gauss-Seidel) on the same
    # hierarchy: 24 on the layer; its Jacobi smoother 67: the matrix-free Chebyshev-Jacobi fine smoother costs
    # amg a third more iterations than Gauss-Seidel would
    model = _voxel_model(_layer_labels(8)) if case == "layer" else _octree_model()
    problem, factor = _Problem(model, _fixed_xmin(model)), 8
    b = rng.standard_normal((problem.n, 3)) * problem.mask.numpy()
    x_j, res_j = problem.solve(b, problem.jacobi, tol=1e-10)
    x_a, res_a = problem.solve(b, problem.amg, tol=1e-10)
    assert res_j.converged and res_a.converged
    assert res_a.iterations * factor <= res_j.iterations, (res_a.iterations, res_j.iterations)
    assert np.linalg.norm(x_a - x_j) <= 1e-6 * np.linalg.norm(x_j)


def test_amg_against_the_geometric_multigrid_on_a_one_voxel_plate(rng):
    # a 32x32x1 plate (one element through its thickness), soft with a stiff row of voxels across it (contrast 1e4),
    # clamped at x-min. Measured (CPU, tol 1e-10): Jacobi 2,003, geometric multigrid 49 (levels 2,178 / 578 / 162
    # nodes: it has the plane to coarsen; the thickness stays one cell), 30 with its smoothed prolongations (what
    # `multigrid_smoothing: auto` picks at this contrast), amg 54 (2,178 nodes / 121 aggregates; pyamg's own host
    # V-cycle with block Gauss-Seidel: 42). Homogeneous plate: Jacobi 1,511, geometric 28, amg 30. So a one-voxel
    # plate is no case for amg: the geometric hierarchy coarsens it as well. The assertion keeps amg within 2x of
    # the (unsmoothed) geometric count and far below Jacobi
    labels = np.ones((32, 32, 1), np.int32)
    labels[:, 16, :] = 2
    model = _voxel_model(labels)
    problem = _Problem(model, _fixed_xmin(model), geometric=True)
    b = rng.standard_normal((problem.n, 3)) * problem.mask.numpy()
    x_j, res_j = problem.solve(b, problem.jacobi, tol=1e-10)
    x_g, res_g = problem.solve(b, problem.mg, tol=1e-10)
    x_a, res_a = problem.solve(b, problem.amg, tol=1e-10)
    assert res_j.converged and res_g.converged and res_a.converged
    its = (res_j.iterations, res_g.iterations, res_a.iterations)
    assert res_a.iterations <= 2 * res_g.iterations and 10 * res_a.iterations <= res_j.iterations, its
    assert np.linalg.norm(x_a - x_g) <= 1e-6 * np.linalg.norm(x_g)


def test_the_float32_cycle_is_the_float64_one_to_rounding(rng):
    model = _voxel_model(_layer_labels(4))
    mask = _fixed_xmin(model)
    p64, p32 = _Problem(model, mask), _Problem(model, mask, scalar=wp.float32)
    r = rng.standard_normal((p64.n, 3)) * mask
    z64, z32 = p64.cycle(r), p32.cycle(r)
    assert np.linalg.norm(z32 - z64) <= 1e-4 * np.linalg.norm(z64)


# ------------------------------------------------------------------------------------------ in a simulation
@pytest.mark.parametrize("analysis", ["static", "dynamic"])
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_a_simulation_with_amg_gives_jacobis_answer(analysis, precision):
    model = _voxel_model(_layer_labels(6))
    mask = _fixed_xmin(model)
    nodes = model.mesh.nodes
    load = np.zeros((1, model.mesh.n_nodes, 3))
    load[0, nodes[:, 0] > nodes[:, 0].max() - 1e-9, 2] = -1e-4  # small: the co-rotational fixed point settles
    rb = ResolvedBoundary(free_mask=mask, force_patterns=NodalPatterns.from_dense(load),
                          force_curves=(LoadCurve(),),
                          target_patterns=NodalPatterns.none(model.mesh.n_nodes), target_curves=())
    out = {}
    for pre in ("jacobi", "amg"):
        s = SolverSettings(analysis=analysis, dt=0.01 if analysis == "dynamic" else 1.0, steps=2, tolerance=1e-10,
                           precision=precision, preconditioner=pre)
        sim = Simulation(model, rb, s, device="cpu")
        stats = [sim.step() for _ in range(2)]
        assert all(st.converged for st in stats)
        out[pre] = (sim.displacement(), sum(st.cg_iterations for st in stats))
        if pre == "amg":  # the layer's stiff cluster is deflated around the cycle (simulate.deflation)
            pc = sim.preconditioner()
            assert isinstance(getattr(pc, "inner", pc), AmgPreconditioner)
    u_j, u_a = out["jacobi"][0], out["amg"][0]
    assert np.linalg.norm(u_a - u_j) <= 1e-7 * np.linalg.norm(u_j)
    assert out["amg"][1] < out["jacobi"][1]
