"""Figure 6 of the paper, for our material parameter: material-aware kernel w(d / rho) of a sampling
point on a material interface, along the bar's axis, for several stiffness ratios.

    python -m benchmarks.plot_kernels      # writes benchmarks/kernel_shapes.png
"""

from __future__ import annotations

import numpy as np


def kernel_along_axis(ratio: float, n: int = 24, h: float = 1.0):
    from simulate import meshless as ml
    from simulate.voxel_mesh import voxel_hex_mesh

    labels = np.ones((n, 2, 2), np.int32)
    labels[n // 2:] = 2  # soft left (label 1), stiff right (label 2)
    mesh = voxel_hex_mesh(labels, np.full(3, h), np.zeros(3), np.eye(3), {1: 0, 2: 1})
    m_mat = ml.material_parameter(np.array([1.0, ratio]))
    ip, ind, w = ml.element_graph(mesh.hexes, mesh.nodes, m_mat[mesh.material])
    x = mesh.nodes
    centre = (n // 2 - 0.5) * h
    src = np.flatnonzero(np.isclose(x[:, 0], centre) & np.isclose(x[:, 1], -0.5 * h) & np.isclose(x[:, 2], -0.5 * h))
    radius = 2.2 * h * m_mat.max()  # the radius build_overlap gives a node touching the softer side
    _, dst, d = ml.bounded_dijkstra(ip, ind, w, src.astype(np.int64), np.array([radius]))
    axis = np.isclose(x[dst, 1], -0.5 * h) & np.isclose(x[dst, 2], -0.5 * h)
    order = np.argsort(x[dst[axis], 0])
    return x[dst[axis], 0][order] - centre, ml.cubic_spline(d[axis][order] / radius), m_mat


def main() -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for ratio in (1.0, 4.0, 30.0, 1000.0):
        xs, ws, m = kernel_along_axis(ratio)
        ax.plot(xs, ws, "o-", ms=3, label=f"E_stiff / E_soft = {ratio:g}  (m_soft = {m[0]:.2f})")
    ax.axvline(0.0, color="grey", lw=1, ls="--")
    ax.text(-0.2, 0.02, "soft", ha="right")
    ax.text(0.2, 0.02, "stiff", ha="left")
    ax.set_xlabel("position along the bar / voxel size (interface at 0)")
    ax.set_ylabel("kernel w(d / rho) of the node at 0")
    ax.set_title("material-aware cubic-spline kernel (eq. 4, 5; m = (E_max / E)^(1/4), capped 2.5)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig("benchmarks/kernel_shapes.png", dpi=120)
    print("benchmarks/kernel_shapes.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
