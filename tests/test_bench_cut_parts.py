"""benchmarks.bench_cut_parts: its records name the cut they timed (a small block here; no times asserted)."""

from benchmarks import records
from benchmarks.bench_cut import layered_block, square_blade
from benchmarks.bench_cut_parts import main
from simulate import cutting


def test_the_records_hold_the_cut_the_parts_were_timed_on(tmp_path):
    out = tmp_path / "r.jsonl"
    assert main(["--sizes", "6", "--faces", "4", "16", "--repeats", "1", "--out", str(out)]) == 0
    recs = records.load_records(out)
    assert [r["name"] for r in recs] == ["cut_parts", "cut_parts"]
    model = layered_block(6)
    for rec, faces in zip(recs, (4, 16), strict=True):
        found = cutting.find_cut(model.mesh, square_blade(6, faces))
        cloning = cutting.clone_nodes(model.mesh.hexes, model.mesh.n_nodes, found)
        assert (rec["elements"], rec["faces_cut"], rec["nodes_cloned"]) == (216, found.n_cut, cloning.n_clones)
        assert rec["faces_cut"] == faces and rec["nodes_cloned"] > 0
        parts = ("find_ms", "clone_ms", "faces_ms", "incidence_ms", "resolve_ms", "hierarchy_ms")
        assert all(rec[k] > 0 for k in parts)
