"""Preprocess speed and memory on a large label volume (issue: 512^3 within 8 GB).

    python -m benchmarks.bench_preprocess [--n 512] [--out benchmarks/results.jsonl]

Writes an n^3 NIfTI (uint8, gzip) of three nested tissues with specks, holes and a wide empty margin,
then runs `hexcut preprocess` on it in a fresh process (so peak RSS is the stage's own) with every
clean-up operation, and reports wall time per operation and the peak resident memory.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.records import append_records, command_line, record

SCENE = """\
name: bench_preprocess
volume: {{path: {path}}}
materials:
  1: {{name: outer, E: 1.0e4, nu: 0.3, density: 1000}}
  2: {{name: inner, E: 1.0e5, nu: 0.3, density: 1000}}
  3: {{name: core, E: 1.0e6, nu: 0.3, density: 1000}}
preprocess:
  - remove_islands: {{min_voxels: 10}}
  - fill_holes: {{}}
  - open: {{radius: 1, labels: [3]}}
  - close: {{radius: 1, labels: [1]}}
  - crop: {{margin: 2}}
  - resample: {{spacing: {coarse}}}
solver: {{dt: 0.01, steps: 1}}
"""


def synthetic_volume(n: int, seed: int = 0) -> np.ndarray:
    """Nested ellipsoids filling the middle ~60% of the box, 0.1% specks of every label, small holes."""
    rng = np.random.default_rng(seed)
    labels = np.zeros((n, n, n), np.uint8)
    c = (n - 1) / 2
    for z in range(n):  # slice by slice: a full float grid of n^3 would cost 3 GB by itself
        x = (np.arange(n)[:, None] - c) / (0.30 * n)
        y = (np.arange(n)[None, :] - c) / (0.25 * n)
        r2 = x * x + y * y + ((z - c) / (0.28 * n)) ** 2
        sl = labels[:, :, z]
        sl[r2 < 1.0] = 1
        sl[r2 < 0.45] = 2
        sl[r2 < 0.12] = 3
    specks = rng.integers(0, n, size=(max(1, n**3 // 1000), 3))
    labels[specks[:, 0], specks[:, 1], specks[:, 2]] = rng.integers(0, 4, size=len(specks)).astype(np.uint8)
    return labels


def run_stage(scene: Path, out: Path) -> dict:
    """`hexcut preprocess` in a child process; its wall time and peak RSS."""
    code = (
        "import resource, sys, time; from pipeline.cli import main; t = time.perf_counter(); "
        "rc = main(['preprocess', sys.argv[1], '--out', sys.argv[2], '--force']); "
        "print('WALL', time.perf_counter() - t); "
        "print('RSS', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); sys.exit(rc)"
    )
    p = subprocess.run([sys.executable, "-c", code, str(scene), str(out)], capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"preprocess failed:\n{p.stdout}\n{p.stderr}")
    wall = float(next(line.split()[1] for line in p.stdout.splitlines() if line.startswith("WALL")))
    rss_kib = int(next(line.split()[1] for line in p.stdout.splitlines() if line.startswith("RSS")))
    return {"wall_s": wall, "peak_rss_gib": rss_kib / 2**20, "peak_rss_bytes": rss_kib * 1024, "log": p.stdout}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results.jsonl"))
    args = ap.parse_args(argv)
    import nibabel as nib

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        labels = synthetic_volume(args.n)
        affine = np.diag([0.5, 0.5, 0.5, 1.0])  # 0.5 mm voxels
        img = nib.Nifti1Image(labels, affine)
        img.header.set_xyzt_units("mm")
        nib.save(img, str(tmp / "big.nii.gz"))
        made = time.perf_counter() - t0
        del labels, img
        scene = tmp / "scene.yaml"
        scene.write_text(SCENE.format(path=tmp / "big.nii.gz", coarse=2.0))  # 2 mm, in the volume's unit
        res = run_stage(scene, tmp / "run")
        prov = json.loads((tmp / "run" / "preprocess.json").read_text())
    ops = {o["operation"]: o["seconds"] for o in prov["operations"]}
    rec = record(
        "preprocess",
        device="cpu",
        elements=None,
        dofs=None,
        steps_per_s=None,
        iterations=None,
        error=None,
        peak_memory_bytes=int(res["peak_rss_bytes"]),
        command=command_line("benchmarks.bench_preprocess", argv),
        n=args.n,
        voxels=args.n**3,
        wall_s=round(res["wall_s"], 2),
        read_s=prov["input"]["seconds"],
        operations_s=ops,
        peak_rss_gib=round(res["peak_rss_gib"], 2),
        output_shape=prov["output"]["shape"],
        python=platform.python_version(),
        volume_write_s=round(made, 1),
    )
    print(json.dumps(rec, indent=1))
    append_records(args.out, [rec])
    return 0


if __name__ == "__main__":
    sys.exit(main())
