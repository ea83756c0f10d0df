"""Plots of benchmarks/results.jsonl: step cost vs problem size, and speed against error.

    python -m benchmarks.plot                # writes benchmarks/speed_vs_size.png, benchmarks/speed_vs_error.png

Uses the newest record of each (device, size) and of each (device, size, tolerance); records in the schema
of benchmarks/records.py (``name`` bench_step / bench_tolerance, ``iterations``, ``error``).
"""

from __future__ import annotations

import sys
from pathlib import Path

from benchmarks.records import load_records as load

HERE = Path(__file__).resolve().parent


def newest(records, key):
    out = {}
    for r in records:
        out[key(r)] = r  # later lines win
    return list(out.values())


def main(argv=None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = HERE / "results.jsonl"
    if not path.exists():
        print(f"plot: no {path}; run make bench first", file=sys.stderr)
        return 2
    recs = load(path)
    steps = newest([r for r in recs if r["name"] == "bench_step"], lambda r: (r["device_name"], r["n"]))
    sweep = newest(
        [r for r in recs if r["name"] == "bench_tolerance"], lambda r: (r["device_name"], r["n"], r["tolerance"])
    )

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for dev in sorted({r["device_name"] for r in steps}):
        rs = sorted((r for r in steps if r["device_name"] == dev), key=lambda r: r["elements"])
        e = [r["elements"] for r in rs]
        a.loglog(e, [1e3 / r["steps_per_s"] for r in rs], "o-", label=f"{dev}: step")
        a.loglog(e, [1e3 * r["cg_iteration_s"] for r in rs], "s--", label=f"{dev}: one CG iteration")
        a.loglog(e, [1e3 * r["cg_iteration_floor_s"] for r in rs], ":", label=f"{dev}: CG bandwidth floor")
        b.semilogx(e, [r["iterations"] for r in rs], "o-", label=dev)
    a.set_xlabel("elements")
    a.set_ylabel("time [ms]")
    a.legend(fontsize=7)
    a.set_title("median step and CG-iteration time")
    b.set_xlabel("elements")
    b.set_ylabel("Jacobi-PCG iterations per step")
    b.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(HERE / "speed_vs_size.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5.5, 4))
    for key in sorted({(r["device_name"], r["n"]) for r in sweep}):
        rs = sorted((r for r in sweep if (r["device_name"], r["n"]) == key), key=lambda r: r["tolerance"])
        ax.loglog(
            [r["error"] for r in rs],
            [r["iterations"] for r in rs],
            "o-",
            label=f"{key[0]}, {rs[0]['elements']} elements",
        )
        for r in rs:
            ax.annotate(
                f"tol {r['tolerance']:.0e}",
                (r["error"], r["iterations"]),
                fontsize=7,
                textcoords="offset points",
                xytext=(4, 2),
            )
    ax.set_xlabel("relative displacement error vs float64 @ 1e-10")
    ax.set_ylabel("PCG iterations per step (cost)")
    ax.set_title("speed against error (float32)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(HERE / "speed_vs_error.png", dpi=110)
    plt.close(fig)
    print(f"plot: {HERE / 'speed_vs_size.png'}, {HERE / 'speed_vs_error.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
