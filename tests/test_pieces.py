"""Pieces nothing holds: the mesh's connected pieces (simulate.pieces), whether the boundary conditions
remove each one's 6 rigid-body motions, the static refusal / dynamic note (pipeline.pieces), and the
`keep` and `remove_unheld` preprocess operations that drop such pieces."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.api import preprocess_digest
from pipeline.errors import InputError
from pipeline.scene import load_scene
from preprocess.operations import Keep, RemoveUnheld, apply_operations
from preprocess.volume import make_volume
from simulate.boundary import BoundaryConditions, Constraint, Selection, resolve
from simulate.model import Constraints
from simulate.octree import octree_hex_mesh
from simulate.pieces import find_pieces, hold_report
from simulate.voxel_mesh import voxel_hex_mesh

ROOT = Path(__file__).resolve().parents[1]
H = 0.01


def _two_blocks():
    """A 10x4x4 block of label 1 and, 3 voxels beyond it, a 3x2x2 block of label 2."""
    labels = np.zeros((16, 4, 4), np.int32)
    labels[:10] = 1
    labels[13:16, 1:3, 1:3] = 2
    return labels


def _mesh(labels, origin=(0.0, 0.0, 0.0)):
    return voxel_hex_mesh(labels, np.full(3, H), np.asarray(origin, float), np.eye(3), {1: 0, 2: 1})


# ------------------------------------------------------------------------------------ find_pieces
def test_two_disjoint_blocks_are_two_pieces():
    mesh = _mesh(_two_blocks(), origin=(1.0, 2.0, 3.0))
    p = find_pieces(mesh)
    assert p.count == 2
    assert p.elements.tolist() == [160, 12] and p.labels == ((1,), (2,))
    np.testing.assert_allclose(p.volume, [160 * H**3, 12 * H**3])
    # voxel centres at origin + i h: the big block spans x in [-h/2, 9.5 h] about the origin
    np.testing.assert_allclose(p.lo[0], [1.0 - H / 2, 2.0 - H / 2, 3.0 - H / 2])
    np.testing.assert_allclose(p.hi[1], [1.0 + 15.5 * H, 2.0 + 2.5 * H, 3.0 + 2.5 * H])
    assert np.all(p.element_piece[mesh.label == 1] == 0) and np.all(p.element_piece[mesh.label == 2] == 1)
    assert np.all(p.node_piece >= 0)


def test_elements_sharing_only_a_corner_are_one_piece():
    labels = np.zeros((2, 2, 2), np.int32)
    labels[0, 0, 0] = labels[1, 1, 1] = 1
    assert find_pieces(_mesh(labels)).count == 1  # the shared node couples them in the stiffness matrix


def test_hanging_node_rows_join_their_masters():
    # two separate elements; a row tying a node of the second to two nodes of the first joins them
    labels = np.zeros((4, 1, 1), np.int32)
    labels[0] = labels[3] = 1
    mesh = _mesh(labels)
    assert find_pieces(mesh).count == 2
    a, b = mesh.hexes[0], mesh.hexes[1]
    rows = Constraints(node=np.array([b[0]], np.int32), row_ptr=np.array([0, 2], np.int32),
                       master=np.array([a[1], a[2]], np.int32), weight=np.array([0.5, 0.5]))
    assert find_pieces(mesh, rows).count == 1


def test_octree_mesh_pieces():
    labels = np.zeros((16, 8, 8), np.int32)
    labels[:8] = 1
    labels[11:, 2:6, 2:6] = 2
    material = np.where(labels > 0, labels - 1, -1).astype(np.int32)
    om = octree_hex_mesh(material, labels, np.full(3, H), np.zeros(3), np.eye(3), 2)
    assert om.constraints.count > 0 and om.mesh.level.max() > 0
    p = find_pieces(om.mesh, om.constraints)
    assert p.count == 2 and p.labels == ((1,), (2,))
    np.testing.assert_allclose(p.volume, [8 * 8 * 8 * H**3, 5 * 4 * 4 * H**3])  # leaves of 8^level voxels
    assert p.elements.sum() == om.mesh.n_elements


def test_a_million_elements_take_seconds():
    import time

    labels = np.ones((100, 100, 100), np.int32)
    labels[50] = 0
    mesh = voxel_hex_mesh(labels, np.full(3, 1e-3), np.zeros(3), np.eye(3), {1: 0})
    t0 = time.perf_counter()
    p = find_pieces(mesh)
    free = np.ones((mesh.n_nodes, 3))
    free[mesh.nodes[:, 0] < 1e-9] = 0.0
    r = hold_report(p, mesh, free)
    assert p.count == 2 and r.rank.tolist() == [6, 0]
    assert time.perf_counter() - t0 < 30.0  # about 1.5 s on 2 shared cores


# ------------------------------------------------------------------------------------ hold_report
def _free(mesh, constraints):
    return resolve(mesh, BoundaryConditions(constraints=tuple(constraints)), np.ones(mesh.n_nodes)).free_mask


def test_hold_report_held_unheld_and_partly_held():
    mesh = _mesh(_two_blocks())
    p = find_pieces(mesh)
    r = hold_report(p, mesh, _free(mesh, [Constraint(Selection(face="xmin"))]))
    assert r.rank.tolist() == [6, 0] and [r.status(k) for k in range(2)] == ["held", "unheld"]
    assert r.prescribed.tolist() == [25 * 3, 0]
    # one fixed node of the small block: its translations go, the 3 rotations about that node stay
    corner = np.argmax(mesh.nodes[:, 0] + mesh.nodes[:, 1] + mesh.nodes[:, 2])
    free = np.ones((mesh.n_nodes, 3))
    free[corner] = 0.0
    r = hold_report(p, mesh, free)
    assert r.rank.tolist() == [0, 3] and r.status(1) == "partly held" and r.partly.tolist() == [False, True]
    # nodes on one line: the rotation about the line stays free; only z fixed on a face: 3 of 6
    line = np.isclose(mesh.nodes[:, 1], 0.015) & np.isclose(mesh.nodes[:, 2], 0.015) & (mesh.nodes[:, 0] < 0.1)
    free = np.ones((mesh.n_nodes, 3))
    free[line] = 0.0
    assert hold_report(p, mesh, free).rank[0] == 5
    r = hold_report(p, mesh, _free(mesh, [Constraint(Selection(face="zmin"), components=(False, False, True))]))
    assert r.rank[0] == 3  # z, and the rotations about x and y


# ------------------------------------------------------------------------------------ the pipeline
SCENE = """\
name: pieces
volume: {{path: vol.npy, spacing: [0.01, 0.01, 0.01]}}
materials:
  1: {{name: tissue, E: 1.0e6, nu: 0.3, density: 1000.0}}
  2: {{name: bone, E: 1.0e7, nu: 0.3, density: 1900.0}}
{preprocess}boundary:
  fixed:
    - {fixed}
loads:
  gravity: {{acceleration: [0, 0, -9.81]}}
solver: {{analysis: {analysis}, corotational: false, dt: 0.01, steps: 2, device: cpu, precision: float64}}
output: {{png: false, vtu: false}}
"""


def _cli(tmp_path, analysis="static", preprocess="", fixed="{face: xmin}", stage="run"):
    np.save(tmp_path / "vol.npy", _two_blocks())
    scene = tmp_path / "scene.yaml"
    scene.write_text(SCENE.format(analysis=analysis, preprocess=preprocess, fixed=fixed))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "WARP_CACHE_PATH": str(ROOT / ".warp-cache")}
    r = subprocess.run([sys.executable, "-m", "pipeline", stage, str(scene), "--out", str(tmp_path / "out"),
                        "--no-progress"], capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    err = [line for line in r.stderr.strip().splitlines() if not line.startswith("Warp CUDA")]
    return r, err


def test_static_scene_with_a_floating_piece_is_a_one_line_error(tmp_path):
    r, err = _cli(tmp_path)
    assert r.returncode == 2, r.stderr
    assert len(err) == 1 and "Traceback" not in r.stderr, err
    line = err[0]
    assert line.startswith(f"hexcut: error: {tmp_path / 'scene.yaml'}: boundary: piece 2 of 2 "), line
    assert "label 2 bone" in line and "12 elements" in line and "held by no boundary condition" in line, line
    assert "bounding box [0.125, 0.005, 0.005]..[0.155, 0.025, 0.025] m" in line, line
    assert "keep: {largest: N}" in line and "remove_unheld" in line, line
    assert not (tmp_path / "out" / "results.h5").exists()


def test_static_scene_with_a_partly_held_piece_is_refused(tmp_path):
    # hold the big block at xmin and the small one at a single corner node: a mechanism
    fixed = "{face: xmin}\n    - {box: [[0.1549, 0.0249, 0.0249], [0.1551, 0.0251, 0.0251]]}"
    r, err = _cli(tmp_path, fixed=fixed)
    assert r.returncode == 2 and len(err) == 1, r.stderr
    assert "piece 2 of 2" in err[0] and "only partly held: its 3 prescribed DoFs stop 3 of its 6" in err[0], err


def test_dynamic_scene_notes_the_free_piece_and_runs(tmp_path):
    r, err = _cli(tmp_path, analysis="dynamic")
    assert r.returncode == 0, r.stderr[-2000:]
    notes = [line for line in r.stdout.splitlines() if line.startswith("simulate: note: ")]
    assert len(notes) == 1, r.stdout
    assert notes[0].startswith("simulate: note: 1 of 2 pieces are held by no boundary condition (they move "
                               "freely): piece 2 of 2 (label 2 bone; 12 elements"), notes
    assert "simulate: the mesh is 2 connected pieces: 1 held, 0 partly held, 1 held by no boundary" in r.stdout
    assert (tmp_path / "out" / "results.h5").exists()


@pytest.mark.parametrize("op", ["keep: {largest: 1, allow_vanish: true}",
                                "keep: {largest: 1, connectivity: 6, allow_vanish: true}",
                                "remove_unheld: {allow_vanish: true}"])
def test_keep_and_remove_unheld_make_the_static_scene_run(op, tmp_path):
    # the small block is all of label 2 (bone), which has a material: removing it takes allow_vanish
    r, err = _cli(tmp_path, preprocess=f"preprocess:\n  - {op}\n")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "simulate: the mesh is 1 connected piece: 1 held" in r.stdout, r.stdout
    name = op.split(":")[0]
    assert (f"preprocess: note: preprocess[0].{name} removed label 2 entirely (12 voxels before it; "
            "allow_vanish: true)") in r.stdout, r.stdout
    prov = json.loads((tmp_path / "out" / "preprocess.json").read_text())
    record = prov["operations"][0]
    assert record["operation"] == name and record["labels_vanished"] == [2]
    assert record["changes"] == {"2->0": 12} and record["label_counts_after"] == {"0": 96, "1": 160}
    if op.startswith("remove_unheld"):
        assert record["parameters"] == {"held_by": ["boundary.fixed[0]: face xmin"], "allow_vanish": True}
    else:
        assert record["parameters"]["largest"] == 1


@pytest.mark.parametrize("op", ["keep: {largest: 1}", "remove_unheld", "remove_unheld: {}"])
def test_keep_and_remove_unheld_that_remove_a_material_label_entirely_are_refused(op, tmp_path):
    r, err = _cli(tmp_path, preprocess=f"preprocess:\n  - {op}\n")
    assert r.returncode == 2 and len(err) == 1 and "Traceback" not in r.stderr, r.stderr
    assert err[0].startswith(f"hexcut: error: {tmp_path / 'scene.yaml'}: preprocess[0].{op.split(':')[0]}: "
                             "removes label 2 (bone) entirely (12 voxels before it), but the scene gives it a "
                             "material: "), err
    assert err[0].endswith("or set allow_vanish: true on this operation to accept that"), err
    assert not (tmp_path / "out" / "volume.h5").exists()


def test_remove_unheld_judges_selections_in_world_coordinates():
    labels = _two_blocks()
    vol = make_volume(labels, np.full(3, H), origin=[1.0, 2.0, 3.0])
    void = frozenset({0})

    def kept(*selections):
        op = RemoveUnheld(BoundaryConditions(constraints=tuple(Constraint(s) for s in selections)))
        out, _ = apply_operations(vol, (op,), void, "s.yaml", log=lambda s: None)
        return sorted(int(v) for v in np.unique(out.labels) if v)

    # a box around the small block's far corner node (world coordinates, voxel corners at +-h/2)
    corner = np.array([1.0 + 15.5 * H, 2.0 + 2.5 * H, 3.0 + 2.5 * H])
    assert kept(Selection(box=(tuple(corner - 1e-4), tuple(corner + 1e-4)))) == [2]
    assert kept(Selection(face="xmax")) == [2] and kept(Selection(face="xmin")) == [1]
    assert kept(Selection(face="zmin")) == [1]  # the small block does not reach the volume's bottom
    assert kept(Selection(label=2), Selection(face="xmin")) == [1, 2]


def test_remove_unheld_touching_nothing_is_an_error():
    vol = make_volume(_two_blocks(), np.full(3, H))
    op = RemoveUnheld(BoundaryConditions(constraints=(Constraint(Selection(box=((5.0, 5, 5), (6.0, 6, 6)))),)))
    with pytest.raises(InputError, match="preprocess\\[0\\].remove_unheld: no boundary entry touches any voxel"):
        apply_operations(vol, (op,), frozenset({0}), "s.yaml", log=lambda s: None)


def test_keep_largest_counts_pieces_by_connectivity():
    labels = np.zeros((6, 6, 1), np.int32)
    labels[0:3, 0:3] = 1  # 9 voxels
    labels[3, 3] = 2  # touches the big piece at a corner only (an edge in 3-D terms)
    labels[5, 0:6] = 1  # 6 voxels, apart
    vol = make_volume(labels, np.full(3, H))
    out, _ = apply_operations(vol, (Keep(1, 26),), frozenset({0}), "s.yaml", log=lambda s: None)
    assert out.labels.sum() == 9 + 2 and out.labels[5].sum() == 0  # the corner-sharing voxel goes with it
    out, _ = apply_operations(vol, (Keep(1, 6),), frozenset({0}), "s.yaml", log=lambda s: None)
    assert out.labels.sum() == 9 and out.labels[3, 3] == 0
    out, _ = apply_operations(vol, (Keep(2, 6),), frozenset({0}), "s.yaml", log=lambda s: None)
    assert out.labels.sum() == 9 + 6


def test_scene_parsing_of_the_two_operations(tmp_path):
    np.save(tmp_path / "vol.npy", _two_blocks())
    scene = tmp_path / "scene.yaml"
    base = SCENE.format(analysis="dynamic", fixed="{face: xmin}", preprocess="{preprocess}")

    def load(pre):
        scene.write_text(base.replace("{preprocess}", pre))
        return load_scene(scene)

    s = load("preprocess:\n  - remove_unheld\n  - keep: {largest: 3}\n")
    assert isinstance(s.preprocess[0], RemoveUnheld) and s.preprocess[0].boundary is s.boundary
    assert s.preprocess[1] == Keep(largest=3, connectivity=26)
    with_remove = preprocess_digest(s)
    scene.write_text(base.replace("{preprocess}", "preprocess:\n  - remove_unheld\n  - keep: {largest: 3}\n")
                     .replace("{face: xmin}", "{face: xmax}"))
    assert preprocess_digest(load_scene(scene)) != with_remove  # the boundary decides what remove_unheld keeps
    scene.write_text(base.replace("{preprocess}", "preprocess:\n  - keep: {largest: 3}\n"))
    keep_only = preprocess_digest(load_scene(scene))
    scene.write_text(base.replace("{preprocess}", "preprocess:\n  - keep: {largest: 3}\n")
                     .replace("{face: xmin}", "{face: xmax}"))
    assert preprocess_digest(load_scene(scene)) == keep_only  # without it, the boundary is no input
    for pre, field in (("preprocess:\n  - keep: {}\n", "preprocess[0].keep.largest"),
                       ("preprocess:\n  - keep: {largest: 0}\n", "preprocess[0].keep.largest"),
                       ("preprocess:\n  - keep: {largest: 1, connectivity: 4}\n", "preprocess[0].keep.connectivity"),
                       ("preprocess:\n  - remove_unheld: {largest: 1}\n", "preprocess[0].remove_unheld")):
        with pytest.raises(InputError, match=f": {field.replace('[', '.').replace(']', '.')}: "):
            load(pre)
    scene.write_text(base.replace("{preprocess}", "preprocess:\n  - remove_unheld\n")
                     .replace("boundary:\n  fixed:\n    - {face: xmin}\n", ""))
    with pytest.raises(InputError, match="preprocess.0..remove_unheld: needs boundary.fixed"):
        load_scene(scene)
