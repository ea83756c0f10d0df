"""``results.h5``: the simulate stage's artifact, written as the run goes (h5py).

    /mesh/nodes (N, 3) float64, /mesh/hexes (E, 8) int32, /mesh/material_id (E,) int32, /mesh/label (E,)
    /series/<stat>       (S,)  one entry per time step: step, time, wall_s, cg_iterations, residual,
                               nonlinear_iterations, kinetic_energy, elastic_energy, external_work,
                               coupling_iterations, coupling_residual
    /fields/step (K,) int32, /fields/time (K,) float64      the output steps (step 0 = initial state)
    /fields/displacement (K, N, 3), /fields/velocity (K, N, 3)        point data [m], [m/s]
    /fields/stress (K, E, 3, 3) [Pa], /fields/von_mises (K, E) [Pa]     cell data (Cauchy, centre)
    /overlap/elements (B,) int32, /overlap/nodes (n,) int32, /overlap/interface (n,) bool   hybrid runs
    /fields/efg_correction (K, N, 3)   hybrid runs: what the coupling changed in the step's increment [m]
    /checkpoint          the last good state: u, v, guess (float64), coupling/{W, SW} (hybrid memory), attrs
                         step, time, external_work, prescribed_work, precision_rung (the last output step; a run
                         stopped by a failed solve: the step before it); also in results.checkpoint.h5
    /series/converged, /series/failure   per step: every solve converged, else why not (simulate.simulation)
    attrs: scene (the scene file's text), hexcut_version, git_commit, device, precision, analysis,
           corotational, started, finished, inputs_digest, complete (True only once finished),
           resume_digest (what a partial file may be resumed under: the model, loads, boundary, analysis, dt),
           failed_steps, notes

A run is written as ``results.h5.partial`` (complete = False) and renamed to ``results.h5`` once finished;
however it stops, ``hexcut simulate --resume`` continues it from its checkpoint.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import h5py
import numpy as np

from simulate.model import Model
from simulate.simulation import StepStats

SERIES_FIELDS = tuple(f.name for f in fields(StepStats))
_FIELD_NAMES = ("step", "time", "displacement", "velocity", "stress", "von_mises")


@dataclass(frozen=True, eq=False)
class Checkpoint:
    step: int
    time: float
    external_work: float
    u: np.ndarray  #: (N, 3) float64
    v: np.ndarray  #: (N, 3) float64
    guess: np.ndarray  #: (N, 3) float64 the solver's warm start (last increment), for a bit-identical resume
    prescribed_work: float = 0.0
    precision_rung: int | None = None  #: simulate.simulation.PRECISION_RUNGS index the run stood on (None: unknown)
    coupling: dict | None = None  #: the hybrid coupling's memory (simulate.hybrid.HybridCoupling.memory_state)


class ResultsWriter:
    """Streams one run into an HDF5 file. ``resume=True`` reopens a partial file at its checkpoint."""

    def __init__(self, path: Path, model: Model, field_dtype=np.float32, inputs_digest: str = "",
                 resume: bool = False, overlap=None, resume_digest: str = "", checkpoint_path: Path | None = None):
        self.path = Path(path)
        #: a sidecar file that holds the last checkpoint, replaced atomically (written whole, synced,
        #: renamed): a kill at any moment leaves a complete one, whatever state the results file is in
        self.checkpoint_path = Path(checkpoint_path) if checkpoint_path is not None else None
        if resume:
            self.f = h5py.File(self.path, "a")
            self._d = {k: self.f["fields"][k] for k in _FIELD_NAMES + ("efg_correction",) if k in self.f["fields"]}
            self._s = {k: self.f["series"][k] for k in SERIES_FIELDS}
            self._truncate(self.checkpoint().step)
            self.f.attrs["inputs_digest"] = inputs_digest
            return
        self.f = h5py.File(self.path, "w")
        self.f.attrs["complete"] = False
        self.f.attrs["inputs_digest"] = inputs_digest
        self.f.attrs["resume_digest"] = resume_digest
        m = model.mesh
        g = self.f.create_group("mesh")
        g.create_dataset("nodes", data=m.nodes)
        g.create_dataset("hexes", data=m.hexes.astype(np.int32))
        g.create_dataset("material_id", data=m.material.astype(np.int32))
        g.create_dataset("label", data=m.label.astype(np.int32))
        n, e = m.n_nodes, m.n_elements
        fg = self.f.create_group("fields")

        def grow(group, name, shape, dtype, compress=True):
            opts = {"compression": "gzip", "compression_opts": 1} if compress else {}
            return group.create_dataset(name, shape=(0,) + shape, maxshape=(None,) + shape, dtype=dtype,
                                        chunks=(1,) + shape if shape else (1024,), **opts)

        self._d = {
            "step": grow(fg, "step", (), np.int32, False),
            "time": grow(fg, "time", (), np.float64, False),
            "displacement": grow(fg, "displacement", (n, 3), field_dtype),
            "velocity": grow(fg, "velocity", (n, 3), field_dtype),
            "stress": grow(fg, "stress", (e, 3, 3), np.float32),
            "von_mises": grow(fg, "von_mises", (e,), np.float32),
        }
        if overlap is not None:
            og = self.f.create_group("overlap")
            og.create_dataset("elements", data=overlap.elements.astype(np.int32))
            og.create_dataset("nodes", data=overlap.nodes.astype(np.int32))
            og.create_dataset("interface", data=overlap.interface.astype(bool))
            self._d["efg_correction"] = grow(fg, "efg_correction", (n, 3), field_dtype)
        sg = self.f.create_group("series")
        kinds = {"step": np.int32, "cg_iterations": np.int32, "nonlinear_iterations": np.int32,
                 "coupling_iterations": np.int32, "refinements": np.int32, "converged": np.bool_,
                 "failure": h5py.string_dtype()}
        self._s = {k: grow(sg, k, (), kinds.get(k, np.float64), False) for k in SERIES_FIELDS}

    @staticmethod
    def _append(d, value) -> None:
        k = d.shape[0]
        d.resize(k + 1, axis=0)
        d[k] = value

    def _truncate(self, step: int) -> None:
        keep_f = int(np.count_nonzero(self._d["step"][()] <= step))
        for d in self._d.values():
            d.resize(keep_f, axis=0)
        keep_s = int(np.count_nonzero(self._s["step"][()] <= step))
        for d in self._s.values():
            d.resize(keep_s, axis=0)

    def add_output(self, step: int, time: float, u, v, stress, von_mises, external_work: float, guess,
                   efg_correction=None, prescribed_work: float = 0.0, precision_rung: int = 0,
                   coupling: dict | None = None) -> None:
        for name, value in (("step", step), ("time", time), ("displacement", u), ("velocity", v),
                            ("stress", stress), ("von_mises", von_mises)):
            self._append(self._d[name], value)
        if "efg_correction" in self._d:
            self._append(self._d["efg_correction"], np.zeros_like(u) if efg_correction is None else efg_correction)
        self.write_checkpoint(step, time, external_work, u, v, guess, prescribed_work, precision_rung, coupling)

    def write_checkpoint(self, step: int, time: float, external_work: float, u, v, guess,
                         prescribed_work: float = 0.0, precision_rung: int = 0, coupling: dict | None = None) -> None:
        """Replace the checkpoint: the state a resumed run starts from."""
        if "checkpoint" in self.f:
            del self.f["checkpoint"]
        c = self.f.create_group("checkpoint")
        c.create_dataset("u", data=np.asarray(u, dtype=np.float64))
        c.create_dataset("v", data=np.asarray(v, dtype=np.float64))
        c.create_dataset("guess", data=np.asarray(guess, dtype=np.float64))
        c.attrs["step"], c.attrs["time"], c.attrs["external_work"] = int(step), float(time), float(external_work)
        c.attrs["prescribed_work"] = float(prescribed_work)
        c.attrs["precision_rung"] = int(precision_rung)
        for name, value in (coupling or {}).items():
            c.create_dataset(f"coupling/{name}", data=np.asarray(value, dtype=np.float64))
        self.f.flush()  # the results up to this step are on disk before the checkpoint that points at them
        if self.checkpoint_path is not None:
            _write_checkpoint_file(self.checkpoint_path, c)

    def add_step(self, stats: StepStats) -> None:
        row = asdict(stats)
        for name in SERIES_FIELDS:
            self._append(self._s[name], row[name])

    def checkpoint(self) -> Checkpoint:
        """The checkpoint to resume from: the sidecar's when there is one (it is always complete)."""
        if self.checkpoint_path is not None and self.checkpoint_path.is_file():
            with h5py.File(self.checkpoint_path, "r") as f:
                return _checkpoint_of(f["checkpoint"])
        return _checkpoint_of(self.f["checkpoint"])

    def close_partial(self) -> None:
        """Close after a stop: the file stays where it is, with its checkpoint, for --resume."""
        self.f.close()

    def close(self, attrs: dict) -> None:
        for k, v in attrs.items():
            self.f.attrs[k] = v
        self.f.attrs["complete"] = True
        self.f.close()


def _checkpoint_of(c) -> Checkpoint:
    return Checkpoint(step=int(c.attrs["step"]), time=float(c.attrs["time"]),
                      external_work=float(c.attrs["external_work"]), u=c["u"][()], v=c["v"][()],
                      guess=c["guess"][()], prescribed_work=float(c.attrs.get("prescribed_work", 0.0)),
                      precision_rung=int(c.attrs["precision_rung"]) if "precision_rung" in c.attrs else None,
                      coupling={k: v[()] for k, v in c["coupling"].items()} if "coupling" in c else None)


def _write_checkpoint_file(path: Path, group) -> None:
    """Copy the checkpoint group into ``path`` as a whole new file, then rename it over the old one."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            group.file.copy(group, f, name="checkpoint")
    except BaseException:
        tmp.unlink(missing_ok=True)  # the previous checkpoint stays the valid one
        raise
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)  # its data on disk before the rename makes it the checkpoint
    finally:
        os.close(fd)
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def partial_digest(path: Path) -> str | None:
    """resume_digest of a partial results file that holds a checkpoint (None otherwise)."""
    try:
        with h5py.File(path, "r") as f:
            if "checkpoint" not in f:
                return None
            d = f.attrs.get("resume_digest")
            return d.decode() if isinstance(d, bytes) else d
    except Exception:
        return None
