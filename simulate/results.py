"""``results.h5``: the simulate stage's artifact, written as the run goes (h5py).

    /mesh/nodes (N, 3) float64, /mesh/hexes (E, 8) int32, /mesh/material_id (E,) int32
    /series/<stat>       (S,)  one entry per time step: step, time, wall_s, cg_iterations, residual,
                               nonlinear_iterations, kinetic_energy, elastic_energy, external_work
    /fields/step (K,) int32, /fields/time (K,) float64      the output steps (step 0 = initial state)
    /fields/displacement (K, N, 3), /fields/velocity (K, N, 3)        point data [m], [m/s]
    /fields/stress (K, E, 3, 3) [Pa], /fields/von_mises (K, E) [Pa]     cell data (Cauchy, centre)
    attrs: scene (the scene file's text), hexcut_version, git_commit, device, precision, analysis,
           corotational, started, finished, inputs_digest, complete (True only once finished)
"""

from __future__ import annotations

from dataclasses import asdict, fields
from pathlib import Path

import h5py
import numpy as np

from simulate.model import Model
from simulate.simulation import StepStats

SERIES_FIELDS = tuple(f.name for f in fields(StepStats))


class ResultsWriter:
    def __init__(self, path: Path, model: Model, field_dtype=np.float32):
        self.path = Path(path)
        self.f = h5py.File(self.path, "w")
        m = model.mesh
        g = self.f.create_group("mesh")
        g.create_dataset("nodes", data=m.nodes)
        g.create_dataset("hexes", data=m.hexes.astype(np.int32))
        g.create_dataset("material_id", data=m.material.astype(np.int32))
        g.create_dataset("label", data=m.label.astype(np.int32))
        n, e = m.n_nodes, m.n_elements
        fg = self.f.create_group("fields")

        def grow(name, shape, dtype):
            chunk = (1,) + shape
            return fg.create_dataset(name, shape=(0,) + shape, maxshape=(None,) + shape, dtype=dtype, chunks=chunk,
                                     compression="gzip", compression_opts=1)

        self._d = {
            "step": fg.create_dataset("step", shape=(0,), maxshape=(None,), dtype=np.int32),
            "time": fg.create_dataset("time", shape=(0,), maxshape=(None,), dtype=np.float64),
            "displacement": grow("displacement", (n, 3), field_dtype),
            "velocity": grow("velocity", (n, 3), field_dtype),
            "stress": grow("stress", (e, 3, 3), np.float32),
            "von_mises": grow("von_mises", (e,), np.float32),
        }
        self._series: list[StepStats] = []

    def add_output(self, step: int, time: float, u, v, stress, von_mises) -> None:
        k = self._d["step"].shape[0]
        for name, value in (("step", step), ("time", time), ("displacement", u), ("velocity", v),
                            ("stress", stress), ("von_mises", von_mises)):
            d = self._d[name]
            d.resize(k + 1, axis=0)
            d[k] = value
        self.f.flush()

    def add_step(self, stats: StepStats) -> None:
        self._series.append(stats)

    def close(self, attrs: dict) -> None:
        g = self.f.create_group("series")
        rows = [asdict(s) for s in self._series]
        for name in SERIES_FIELDS:
            g.create_dataset(name, data=np.array([r[name] for r in rows]))
        for k, v in attrs.items():
            self.f.attrs[k] = v
        self.f.attrs["complete"] = True
        self.f.close()

    def abort(self) -> None:
        try:
            self.f.close()
        finally:
            self.path.unlink(missing_ok=True)


def read_series(path: Path) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as f:
        return {k: f["series"][k][()] for k in f["series"]}
