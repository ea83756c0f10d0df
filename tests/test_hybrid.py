"""Hybrid FEM/EFG coupling (simulate.hybrid): coupling iterations over domain-parallel solves, with the
material-aware EFG overlap and the interface memory as their correction, tend to the monolithic
solution, reproduce a linear field across the overlap, carry what they learnt across time steps (also
through a rigid rotation), and the pipeline writes the overlap and the correction field."""

import numpy as np
import pytest

from simulate.boundary import BoundaryConditions, Constraint, Selection, Traction, prescribed_on_hull, resolve
from simulate.model import Material, Model
from simulate.settings import SolverSettings
from simulate.simulation import Simulation
from simulate.voxel_mesh import voxel_hex_mesh

BASE = dict(analysis="static", corotational=False, dt=1.0, steps=1, tolerance=1e-12, max_iterations=20000,
            precision="float64")


def _bar(contrast: float, shape=(9, 3, 3)):
    labels = np.ones(shape, np.int32)
    labels[shape[0] // 3: 2 * shape[0] // 3] = 2  # soft | stiff | soft: three sub-domains, two interfaces
    mats = (Material("soft", 1, 1e6, 0.3, 1000.0), Material("stiff", 2, 1e6 * contrast, 0.3, 1000.0))
    return Model(voxel_hex_mesh(labels, np.full(3, 0.01), np.zeros(3), np.eye(3), {1: 0, 2: 1}), mats)


def test_patch_test_across_the_overlap(rng):
    model = _bar(contrast=30.0)
    A = rng.normal(scale=1e-3, size=(3, 3))
    exact = model.mesh.nodes @ A.T
    bc = prescribed_on_hull(model.mesh, exact)
    # heterogeneous: a linear field is an equilibrium only where the material is uniform, so use one E
    model = Model(model.mesh, (Material("a", 1, 1e6, 0.3, 1000.0), Material("b", 2, 1e6, 0.3, 1000.0)))
    sim = Simulation(model, bc, SolverSettings(**BASE, coupling="hybrid", coupling_iterations=200,
                                               coupling_tolerance=1e-13), device="cpu")
    assert sim.coupling is not None and sim.overlap.interface.sum() > 0
    sim.step()
    assert np.max(np.abs(sim.displacement() - exact)) <= 1e-10 * np.max(np.abs(exact))


@pytest.mark.parametrize("contrast", [1.0, 30.0])
def test_hybrid_tends_to_the_monolithic_solution(contrast):
    model = _bar(contrast)
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),),
                            tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, -1e3)),))
    rb = resolve(model.mesh, bc, model.lumped_mass())
    ref = Simulation(model, rb, SolverSettings(**BASE), device="cpu")
    ref.step()
    u_ref = ref.displacement()
    errors = []
    for iterations in (2, 8, 60):
        # no warm-up: the first solve runs exactly `iterations` (with memory empty it would converge)
        sim = Simulation(model, rb, SolverSettings(**BASE, coupling="hybrid", coupling_iterations=iterations,
                                                   coupling_tolerance=1e-12, coupling_warmup=0), device="cpu")
        sim.step()
        errors.append(np.linalg.norm(sim.displacement() - u_ref) / np.linalg.norm(u_ref))
    assert errors[-1] < 1e-8, errors  # converged: the monolithic solution
    assert errors[1] < errors[0], errors


def test_a_homogeneous_scene_builds_no_meshless_layer():
    labels = np.ones((6, 3, 3), np.int32)
    model = Model(voxel_hex_mesh(labels, np.full(3, 0.01), np.zeros(3), np.eye(3), {1: 0}),
                  (Material("a", 1, 1e6, 0.3, 1000.0),))
    bc = resolve(model.mesh, BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),)),
                 model.lumped_mass())
    sim = Simulation(model, bc, SolverSettings(**BASE, coupling="hybrid"), device="cpu")
    assert sim.coupling is None and sim.overlap is None


def test_sub_domains_that_do_not_touch_build_no_meshless_layer():
    """Two materials a voxel apart: two sub-domains but no interface, so nothing to couple (this
    raised 'no interface between sub-domains' before)."""
    labels = np.zeros((7, 3, 3), np.int32)
    labels[:3], labels[4:] = 1, 2
    model = Model(voxel_hex_mesh(labels, np.full(3, 0.01), np.zeros(3), np.eye(3), {1: 0, 2: 1}),
                  (Material("a", 1, 1e6, 0.3, 1000.0), Material("b", 2, 3e7, 0.3, 1000.0)))
    bc = resolve(model.mesh, BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),
                                                             Constraint(Selection(face="xmax")))),
                 model.lumped_mass())
    sim = Simulation(model, bc, SolverSettings(**BASE, coupling="hybrid"), device="cpu")
    assert sim.coupling is None and sim.overlap is None


def test_an_overlap_that_holds_most_of_the_body_is_named_before_the_set_up():
    """A one-voxel skin around a core: two rings around the interface hold every element, so the meshless layer
    is the whole body (the Armadillo's skin made its EFG factorisation take minutes). The thick sub-domains of
    the bar leave the overlap a layer, and nothing is said."""
    from simulate.overlap import WHOLE_BODY_ELEMENTS, WHOLE_BODY_SHARE, overlap_elements, whole_body_overlap_note

    labels = np.ones((12, 12, 12), np.int32)
    labels[1:-1, 1:-1, 1:-1] = 2
    skin = Model(voxel_hex_mesh(labels, np.full(3, 0.01), np.zeros(3), np.eye(3), {1: 0, 2: 1}),
                 (Material("skin", 1, 1e6, 0.3, 1000.0), Material("core", 2, 3e7, 0.3, 1000.0)))
    share = overlap_elements(skin, 2).size / skin.mesh.n_elements
    assert share > WHOLE_BODY_SHARE and overlap_elements(skin, 2).size >= WHOLE_BODY_ELEMENTS
    note = whole_body_overlap_note(skin, 2)
    assert note is not None and f"{100 * share:.0f}% of the {skin.mesh.n_elements} elements" in note
    assert "coupling: monolithic" in note
    bar = _bar(10.0, shape=(30, 3, 3))
    assert overlap_elements(bar, 2).size / bar.mesh.n_elements <= WHOLE_BODY_SHARE
    assert whole_body_overlap_note(bar, 2) is None
    small = Model(voxel_hex_mesh(labels[:6, :6, :6], np.full(3, 0.01), np.zeros(3), np.eye(3), {1: 0, 2: 1}),
                  skin.materials)  # all overlap, but 216 elements: a system that factorises in moments
    assert whole_body_overlap_note(small, 2) is None


def _dynamic_bar(contrast: float, corotational: bool):
    model = _bar(contrast, shape=(12, 3, 3))
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),),
                            tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, -2e3)),))
    rb = resolve(model.mesh, bc, model.lumped_mass())
    base = dict(BASE, analysis="dynamic", corotational=corotational, dt=1 / 60, rayleigh_alpha=0.5,
                rayleigh_beta=5e-4)
    return model, rb, base


def test_one_coupling_iteration_per_step_follows_the_monolithic_run():
    """Algorithm 1 as the paper runs it (one correction per step) stays on the monolithic trajectory
    once the first solve has filled the memory: small strain, contrast 30, 12 steps. Measured: worst
    step 3.7e-3 (step 6), last 1.6e-4 (benchmarks/RESULTS.md has the larger scenes); the bound is the
    issue's 1%."""
    model, rb, base = _dynamic_bar(30.0, corotational=False)
    ref = Simulation(model, rb, SolverSettings(**base), device="cpu")
    sim = Simulation(model, rb, SolverSettings(**base, coupling="hybrid", coupling_iterations=1,
                                               coupling_tolerance=1e-3), device="cpu")
    worst = 0.0
    for n in range(12):
        ref.step()
        sim.step()
        u = ref.displacement()
        worst = max(worst, np.linalg.norm(sim.displacement() - u) / np.linalg.norm(u))
        if n > 0:  # the memory is used, not relearnt
            assert sim.coupling.stats.iterations <= 1 and sim.coupling.stats.forgotten == 0
    assert worst < 1e-2, worst


def test_the_memory_stays_exact_over_a_long_run():
    """Measured pairs of a symmetric S have a symmetric Gram matrix W^T S W. Kept as measured, the
    memory's stays symmetric to round-off over 120 steps and is never found stale (measured: 1.4e-10).
    Orthogonalising each new pair against the memory (the previous version) compounded the pairs'
    errors: the asymmetry grew to 4e-1 by step 100 and the memory was relearnt at steps 101 and 143."""
    model, rb, base = _dynamic_bar(30.0, corotational=False)
    sim = Simulation(model, rb, SolverSettings(**base, coupling="hybrid", coupling_iterations=1,
                                               coupling_tolerance=1e-3), device="cpu")
    for _ in range(120):
        sim.step()
        assert sim.coupling.stats.forgotten == 0
    G = sim.coupling.W.T @ sim.coupling.SW
    assert G.shape[0] > 20
    assert np.abs(G - G.T).max() <= 1e-6 * np.abs(np.diag(G)).max()


def test_the_memory_is_kept_in_the_corotated_frame(rng):
    """A rigid rotation of the whole state rotates S node by node (S' = Q S Q^T): the remembered pairs,
    carried in the co-rotated frame, predict the rotated operator as well as the unrotated one."""
    model, rb, base = _dynamic_bar(30.0, corotational=True)
    sim = Simulation(model, rb, SolverSettings(**base, coupling="hybrid", coupling_iterations=1,
                                               coupling_tolerance=1e-3), device="cpu")
    sim.step()
    cpl = sim.coupling
    assert cpl.W.shape[1] > 3
    zero = sim.vec3_array(np.zeros((sim.n_nodes, 3)))
    z = sim.vec3_array(np.zeros((sim.n_nodes, 3)))

    def apply_S(d):
        cpl._xg.assign(cpl._scatter(d))
        z.zero_()
        cpl._domain_solve(zero, cpl._xg, z, sim._inv_diag, 1e-13, 20000)
        return cpl._response(z)

    X, u0 = model.mesh.nodes, sim.displacement()
    mismatch = []
    for angle in (0.0, 0.5):
        c, s_ = np.cos(angle), np.sin(angle)
        Q = np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]])
        sim.set_state(u=(X + u0) @ Q.T - X)
        q = cpl._node_rotations()
        W, SW = cpl._rotate(q, cpl.W), cpl._rotate(q, cpl.SW)
        mismatch.append(max(np.linalg.norm(apply_S(W[:, j]) - SW[:, j]) / np.linalg.norm(SW[:, j])
                            for j in range(W.shape[1])))
    assert mismatch[1] <= 1.01 * mismatch[0] + 1e-9, mismatch


def _two_beams_scene(path, solver: str, loads: str = "{}"):
    """A small two-material scene file (8x2x2 beams phantom) with the given solver keys."""
    path.write_text(f"""name: {path.stem}
volume: {{phantom: beams, size: [8, 2, 2], spacing: [0.01, 0.01, 0.01]}}
materials:
  1: {{name: a, E: 1.0e7, nu: 0.3, density: 1000.0}}
  2: {{name: b, E: 3.0e5, nu: 0.3, density: 1000.0}}
boundary: {{fixed: [{{face: xmin}}]}}
loads: {loads}
solver: {{dt: 0.01, {solver}}}
output: {{every: 1, png: false}}
""")
    return path


def test_pipeline_writes_the_overlap_and_the_correction_field(tmp_path):
    import meshio
    import h5py

    from pipeline.cli import main

    scene = _two_beams_scene(tmp_path / "two.yaml", "steps: 3, coupling: hybrid, corotational: false, "
                             "precision: float64, tolerance: 1.0e-10",
                             loads="{traction: [{face: xmax, value: [0, 0, -1.0e3]}]}")
    out = tmp_path / "out"
    assert main(["run", str(scene), "--out", str(out), "--no-progress"]) == 0
    with h5py.File(out / "results.h5") as f:
        assert f.attrs["coupling"] == "hybrid"
        elements = f["overlap/elements"][()]
        assert 0 < len(elements) < f["mesh/hexes"].shape[0]
        corr = f["fields/efg_correction"][()]
        assert corr.shape == f["fields/displacement"].shape and np.abs(corr[1:]).max() > 0
        assert np.all(corr[0] == 0)  # the initial state has had no correction
        assert f["series/coupling_iterations"][0] > 0
    vtu = meshio.read(out / "post" / "step_00003.vtu")
    overlap = vtu.cell_data["overlap"][0]
    assert sorted(np.flatnonzero(overlap)) == sorted(elements)
    assert "efg_correction" in vtu.point_data


def test_the_simulate_stage_warns_of_co_rotation_with_few_coupling_iterations(tmp_path, capsys):
    """Co-rotational hybrid runs with 1 or 3 coupling iterations per step strayed up to 53% and 15%
    from the monolithic ones (benchmarks/RESULTS.md): the stage says so, once, and still runs."""
    from pipeline.cli import main

    scene = _two_beams_scene(tmp_path / "rot.yaml", "steps: 1, coupling: hybrid, coupling_iterations: 1, "
                             "precision: float64")
    assert main(["run", str(scene), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert out.count("hybrid coupling under co-rotation with coupling_iterations 1") == 1
    assert "float32" not in out
    # float32 domain solves are too inexact for the interface memory: the hybrid solves in float64, says a note
    scene.write_text(scene.read_text().replace("coupling_iterations: 1, precision: float64",
                                               "corotational: false, precision: float32"))
    assert main(["run", str(scene), "--out", str(tmp_path / "out32"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "hybrid coupling solves in float64" in out and "co-rotation" not in out


def test_multigrid_domain_solves_reach_the_same_coupled_answer_in_far_fewer_iterations():
    # the domain-parallel solves (interface held) under the geometric V-cycle of the domain mask, against
    # Jacobi: the coupling converged to the monolithic solution either way; measured here 750 vs 7,482
    # domain CG iterations at contrast 1e3 on a 30 x 4 x 4 bar
    model = _bar(1e3, shape=(30, 4, 4))
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),),
                            tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, -1e3)),))
    rb = resolve(model.mesh, bc, model.lumped_mass())
    ref = Simulation(model, rb, SolverSettings(**BASE), device="cpu")
    ref.step()
    out = {}
    for pre in ("jacobi", "multigrid"):
        sim = Simulation(model, rb, SolverSettings(**BASE, preconditioner=pre, coupling="hybrid",
                                                   coupling_iterations=60, coupling_tolerance=1e-12), device="cpu")
        assert sim.step().converged
        out[pre] = (sim.displacement(), sim.coupling.stats.domain_cg_iterations)
    for u, _ in out.values():
        assert np.linalg.norm(u - ref.displacement()) <= 1e-7 * np.linalg.norm(ref.displacement())
    assert out["multigrid"][1] * 5 <= out["jacobi"][1], (out["multigrid"][1], out["jacobi"][1])


def test_a_coupling_that_stops_above_its_tolerance_is_flagged_and_warned_of(tmp_path, capsys):
    """A hybrid step whose coupling stops at solver.coupling_iterations above solver.coupling_tolerance converged
    to that approximation, not to the coupled answer: results.h5 marks it (series/coupling_reached False), the
    stage warns once with the count and the largest interface residual, and report.json counts it. With room to
    reach the tolerance, nothing is marked or said."""
    import json

    import h5py

    from pipeline.cli import main

    loads = "{traction: [{face: xmax, value: [0, 0, -1.0e3]}]}"
    # co-rotational, one coupling iteration a step: the first step learns the interface (its warm-up), the next
    # two stop after one iteration with the memory gone stale under the rotations (measured: interface residuals
    # 0.094 and 0.53 of the loads, against a target of 1e-9 of the first)
    scene = _two_beams_scene(tmp_path / "short.yaml", "steps: 3, coupling: hybrid, precision: float64, "
                             "tolerance: 1.0e-10, coupling_iterations: 1, coupling_tolerance: 1.0e-9", loads)
    assert main(["run", str(scene), "--out", str(tmp_path / "short"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    warned = [line for line in out.splitlines() if "stopped at solver.coupling_iterations (1)" in line]
    assert len(warned) == 1 and "in 2 of the 3 steps run" in warned[0]
    with h5py.File(tmp_path / "short" / "results.h5") as f:
        reached = f["series/coupling_reached"][()]
        residual = f["series/coupling_residual"][()]
        assert reached.tolist() == [True, False, False] and residual[1:].min() > 1e-3
        assert f"{residual.max():.2e}, step {int(np.argmax(residual)) + 1}" in warned[0]
        assert f["series/converged"][()].all()  # to the approximation asked for
    report = json.loads((tmp_path / "short" / "report.json").read_text())
    assert report["summary"]["coupling_short_steps"] == 2 and report["summary"]["failed_steps"] == 0

    scene.write_text(scene.read_text().replace("coupling_iterations: 1, coupling_tolerance: 1.0e-9",
                                               "coupling_iterations: 200, coupling_tolerance: 1.0e-6"))
    assert main(["run", str(scene), "--out", str(tmp_path / "room"), "--no-progress"]) == 0
    assert "solver.coupling_iterations" not in capsys.readouterr().out
    with h5py.File(tmp_path / "room" / "results.h5") as f:
        assert f["series/coupling_reached"][()].all()
    assert json.loads((tmp_path / "room" / "report.json").read_text())["summary"]["coupling_short_steps"] == 0
