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


def test_the_ab_comparison_checks_the_outputs_and_records_both_trees(tmp_path):
    """benchmarks.cut_parts_ab against this tree itself (the same outputs), and against a copy whose clone search
    gives another result: refused, exit 1, nothing recorded."""
    from pathlib import Path

    from benchmarks.cut_parts_ab import main as ab_main

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "r.jsonl"
    assert ab_main(["--base", str(root), "--n", "6", "--faces", "16", "--repeats", "1", "--out", str(out)]) == 0
    (rec,) = records.load_records(out)
    assert rec["name"] == "cut_parts_ab" and rec["elements"] == 216 and rec["faces_cut"] == 16
    assert all(rec[f"{p}_ms"] > 0 and rec[f"{p}_ms_base"] > 0 for p in ("find", "clone", "faces"))
    broken = tmp_path / "broken" / "simulate"
    broken.mkdir(parents=True)
    source = (root / "simulate" / "cutting.py").read_text()
    numbering = "new_id[clone_rows] = n_nodes + np.arange(clone_rows.size)"
    assert numbering in source
    (broken / "cutting.py").write_text(source.replace(numbering, numbering + "[::-1]"))  # clones numbered backwards
    assert ab_main(["--base", str(broken.parent), "--n", "6", "--faces", "16", "--repeats", "1",
                    "--out", str(tmp_path / "b.jsonl")]) == 1
    assert not (tmp_path / "b.jsonl").exists()
