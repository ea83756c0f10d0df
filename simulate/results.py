"""``results.h5``: the simulate stage's artifact, written as the run goes (h5py).

    /mesh/nodes (N, 3) float64, /mesh/hexes (E, 8) int32, /mesh/material_id (E,) int32, /mesh/label (E,)
    /series/<stat>       (S,)  one entry per time step: step, time, wall_s, cg_iterations, residual,
                               nonlinear_iterations, kinetic_energy, elastic_energy, external_work,
                               coupling_iterations, coupling_residual, coupling_reached (hybrid: the
                               coupling reached coupling_tolerance; False: it stopped at coupling_iterations)
    /fields/step (K,) int32, /fields/time (K,) float64      the output steps (step 0 = initial state)
    /fields/displacement (K, N, 3), /fields/velocity (K, N, 3)        point data [m], [m/s]
    /fields/stress (K, E, 3, 3) [Pa], /fields/von_mises (K, E) [Pa]     cell data (Cauchy, centre)
    /overlap/elements (B,) int32, /overlap/nodes (n,) int32, /overlap/interface (n,) bool   hybrid runs
    /fields/efg_correction (K, N, 3)   hybrid runs: what the coupling changed in the step's increment [m]
    /series/converged, /series/failure   per step: every solve converged, else why not (simulate.simulation)
    /topologies/<k>   cutting runs, one group per topology change k = 1, 2, ... (k = 0 is /mesh and /fields):
                      nodes (N_k, 3) rest positions, node_grid_index (N_k, 3), hexes (E, 8), origin (N_k,) the
                      node of /mesh each node is a copy of (-1: a node a refinement made), refined (K,) the
                      elements of topology k - 1 split to level 0 before the cut (none: a cut alone),
                      node_parent (N_k,) the node of topology k - 1 (after that refinement, if any) each node
                      copies, element_parent (E,) the element of topology k - 1 each element lies in (a cut
                      alone: the identity), cut_faces (F, 2) every face cut so far as its two elements,
                      material_id, label, level, subdomain (octree models), attrs step (the first step it holds),
                      overlap_elements (a hybrid run's overlap on the cut model);
                      fields/{step, time, displacement, velocity, stress, von_mises} as /fields, its outputs
    /topology_events/<stat>   cutting runs, one entry per cut: step, time, faces_cut, nodes_cloned, nodes,
                              find_ms, clone_ms, rebuild_ms, hierarchy_ms, preconditioner_ms,
                              elements_refined, elements, refine_ms, remap_ms (simulate.cut_stepper.TopologyEvent)
    attrs: scene (the scene file's text), hexcut_version, git_commit, device, precision, analysis,
           corotational, started, finished, inputs_digest, complete (True only once finished),
           resume_digest (what a partial file may be resumed under: the model, loads, boundary, analysis, dt),
           failed_steps, notes

The checkpoint is not in this file but beside it, in ``results.checkpoint.h5`` (built in memory, written whole,
synced, renamed): /checkpoint/{u, v, guess} (float64), coupling/{W, SW} (hybrid memory), attrs step, time,
external_work, prescribed_work, precision_rung: the last output or checkpoint step (a run stopped by a failed
solve: the step before it); a cutting run adds /checkpoint/topology/{hexes, origin} and attrs topology (index).

A run is written as ``results.h5.partial`` (complete = False) and renamed to ``results.h5`` once finished;
however it stops, ``hexcut simulate --resume`` continues it from its checkpoint. HDF5 writes the partial
through :class:`JournaledFile`: nothing reaches the disk until a flush, and a flush lands whole or not at all
(a full disk, an I/O error or a kill in the middle of it leaves the file as the flush before left it).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import os
import signal
import struct
import threading
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path

import h5py
import numpy as np

from pipeline.artifacts import fsync_dir, named, write_synced
from simulate.model import Model
from simulate.simulation import StepStats

SERIES_FIELDS = tuple(f.name for f in fields(StepStats))
#: /series' dtypes other than float64
_SERIES_KINDS = {"step": np.int32, "cg_iterations": np.int32, "nonlinear_iterations": np.int32,
                 "coupling_iterations": np.int32, "refinements": np.int32, "converged": np.bool_,
                 "coupling_reached": np.bool_, "failure": h5py.string_dtype()}
_FIELD_NAMES = ("step", "time", "displacement", "velocity", "stress", "von_mises")


#: /topology_events' columns (simulate.cut_stepper.TopologyEvent's fields), the integer ones
EVENT_FIELDS = ("step", "time", "faces_cut", "nodes_cloned", "nodes", "find_ms", "clone_ms", "rebuild_ms",
                "hierarchy_ms", "preconditioner_ms", "elements_refined", "elements", "refine_ms", "remap_ms")
_EVENT_INTS = {"step", "faces_cut", "nodes_cloned", "nodes", "elements_refined", "elements"}


def topology_nodes(group, mesh_nodes: np.ndarray) -> np.ndarray:
    """The rest positions of a /topologies/<k> group's nodes (a file written before they were kept: the copies
    of /mesh's its ``origin`` names)."""
    return group["nodes"][()] if "nodes" in group else mesh_nodes[group["origin"][()]]


def _grow(group, name, shape, dtype, compress=True):
    """A dataset of ``shape`` rows that grows along its first axis."""
    opts = {"compression": "gzip", "compression_opts": 1} if compress else {}
    return group.create_dataset(name, shape=(0,) + shape, maxshape=(None,) + shape, dtype=dtype,
                                chunks=(1,) + shape if shape else (1024,), **opts)


def _field_datasets(group, n: int, e: int, field_dtype) -> dict:
    """The output fields of one topology (n nodes, e elements), empty and growing."""
    return {
        "step": _grow(group, "step", (), np.int32, False),
        "time": _grow(group, "time", (), np.float64, False),
        "displacement": _grow(group, "displacement", (n, 3), field_dtype),
        "velocity": _grow(group, "velocity", (n, 3), field_dtype),
        "stress": _grow(group, "stress", (e, 3, 3), field_dtype),
        "von_mises": _grow(group, "von_mises", (e,), field_dtype),
    }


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
    #: a cutting run's topology at the checkpoint: (index, hexes (E, 8), origin (N,)); None before any cut
    topology: tuple | None = None


_DEFERRED_SIGNALS = {signal.SIGINT, signal.SIGTERM}


@contextlib.contextmanager
def signals_deferred():
    """Ctrl-C and SIGTERM wait until the block is done. HDF5 calls back into Python for the partial
    (:class:`JournaledFile`), so an interrupt could otherwise land inside an HDF5 operation half done (a flush
    cut short: that output's checkpoint lost, HDF5's state undefined as it then closes the file); deferred, it
    is raised as the block ends, in hexcut's own code, after the checkpoint being written is complete."""
    if not hasattr(signal, "pthread_sigmask") or threading.current_thread() is not threading.main_thread():
        yield
        return
    # a signal that reached the process just before the mask has its Python handler run at the next bytecode,
    # which may be inside the block (in HDF5's callback into the journaled file): while the block runs, the
    # handlers only note it, and the run's own handler gets it once the block is done
    noted = []
    handlers = {s: signal.signal(s, lambda signum, frame: noted.append(signum)) for s in _DEFERRED_SIGNALS}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _DEFERRED_SIGNALS)
    try:
        yield
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)
        signal.pthread_sigmask(signal.SIG_SETMASK, old)  # one that waited behind the mask goes to its handler now
        for signum in noted:
            handler = handlers[signum]
            if callable(handler):
                handler(signum, None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(signum)


def _deferring_signals(method):
    @functools.wraps(method)
    def wrapper(*args, **kwargs):
        with signals_deferred():
            return method(*args, **kwargs)

    return wrapper


class ResultsWriter:
    """Streams one run into an HDF5 file. ``resume=True`` reopens a partial file at its checkpoint. Every
    method that reaches HDF5 runs with Ctrl-C and SIGTERM deferred (:func:`signals_deferred`)."""

    @_deferring_signals
    def __init__(
        self,
        path: Path,
        model: Model,
        field_dtype=np.float32,
        inputs_digest: str = "",
        resume: bool = False,
        overlap=None,
        resume_digest: str = "",
        checkpoint_path: Path | None = None,
    ):
        self.path = Path(path)
        #: the file that holds the run's checkpoint, replaced atomically (written whole, synced, renamed):
        #: a kill at any moment leaves a complete one, whatever state the results file is in
        self.checkpoint_path = (
            Path(checkpoint_path) if checkpoint_path is not None else self.path.with_name("results.checkpoint.h5")
        )
        self._io = JournaledFile(self.path, create=not resume)
        self._field_dtype = field_dtype  #: of the fields of topologies a cutting run adds
        if resume:
            self.f = h5py.File(self._io, "r+")
            self._d = {k: self.f["fields"][k] for k in _FIELD_NAMES + ("efg_correction",) if k in self.f["fields"]}
            sg = self.f["series"]
            for f in fields(StepStats):  # a column a file of an earlier version lacks: its default, per step
                if f.name not in sg and f.default is not MISSING:
                    kind = _SERIES_KINDS.get(f.name, np.float64)
                    sg.create_dataset(f.name, data=np.full(sg["step"].shape[0], f.default, dtype=kind),
                                      maxshape=(None,), chunks=(1024,), dtype=kind)
            self._s = {k: sg[k] for k in SERIES_FIELDS}
            self._events = None
            if "topology_events" in self.f:
                eg = self.f["topology_events"]
                for name in EVENT_FIELDS:  # a column a file of an earlier version lacks: zeros
                    if name not in eg:
                        eg.create_dataset(name, data=np.zeros(eg["step"].shape[0]), maxshape=(None,), chunks=(256,),
                                          dtype=np.int64 if name in _EVENT_INTS else np.float64)
                self._events = {k: eg[k] for k in EVENT_FIELDS}
            ck = self.checkpoint()
            self._truncate(ck.step, ck.topology[0] if ck.topology is not None else 0)
            self.f.attrs["inputs_digest"] = inputs_digest
            return
        self.f = h5py.File(self._io, "w")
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
        grow = _grow
        self._d = _field_datasets(fg, n, e, field_dtype)
        if overlap is not None:
            og = self.f.create_group("overlap")
            og.create_dataset("elements", data=overlap.elements.astype(np.int32))
            og.create_dataset("nodes", data=overlap.nodes.astype(np.int32))
            og.create_dataset("interface", data=overlap.interface.astype(bool))
            self._d["efg_correction"] = grow(fg, "efg_correction", (n, 3), field_dtype)
        sg = self.f.create_group("series")
        self._s = {k: grow(sg, k, (), _SERIES_KINDS.get(k, np.float64), False) for k in SERIES_FIELDS}
        self._events = None  #: the topology events' datasets, made at the first cut

    @_deferring_signals
    def new_topology(self, model: Model, origin: np.ndarray, step: int, event,
                     overlap_elements: np.ndarray | None = None, change=None) -> int:
        """From ``step`` on, outputs are of the cut ``model`` (``origin``: the /mesh node each node copies);
        ``change`` (simulate.cut_stepper.TopologyChange): how it comes from the topology before; ``event``
        (simulate.cut_stepper.TopologyEvent) goes into /topology_events; ``overlap_elements``: a hybrid run's
        overlap on the cut model. Returns the topology's index."""
        top = self.f.require_group("topologies")
        k = len(top) + 1
        g = top.create_group(str(k))
        m = model.mesh
        g.create_dataset("nodes", data=m.nodes.astype(np.float64))
        g.create_dataset("node_grid_index", data=m.node_grid_index.astype(np.int32))
        g.create_dataset("hexes", data=m.hexes.astype(np.int32))
        g.create_dataset("origin", data=np.asarray(origin, np.int64))
        if change is not None:
            g.create_dataset("node_parent", data=np.asarray(change.node_parent, np.int64))
            g.create_dataset("element_parent", data=np.asarray(change.element_parent, np.int64))
            g.create_dataset("refined", data=np.asarray(change.refined, np.int64))
            g.create_dataset("cut_faces", data=np.asarray(change.cut_faces, np.int64).reshape(-1, 2))
        if "subdomain" in model.domains:
            g.create_dataset("subdomain", data=np.asarray(model.domains["subdomain"], np.int32))
        g.create_dataset("material_id", data=m.material.astype(np.int32))
        g.create_dataset("label", data=m.label.astype(np.int32))
        g.create_dataset("level", data=m.level.astype(np.int8))
        g.attrs["step"] = int(step)
        if overlap_elements is not None:
            g.create_dataset("overlap_elements", data=np.asarray(overlap_elements, np.int32))
        fg = g.create_group("fields")
        self._d = _field_datasets(fg, m.n_nodes, m.n_elements, self._field_dtype)
        if "efg_correction" in self.f["fields"]:  # a hybrid run: the coupling's correction on this topology too
            self._d["efg_correction"] = _grow(fg, "efg_correction", (m.n_nodes, 3), self._field_dtype)
        if self._events is None:
            eg = self.f.create_group("topology_events")
            self._events = {name: eg.create_dataset(name, shape=(0,), maxshape=(None,), chunks=(256,),
                                                    dtype=np.int64 if name in _EVENT_INTS else np.float64)
                            for name in EVENT_FIELDS}
        for name in EVENT_FIELDS:
            self._append(self._events[name], getattr(event, name))
        return k

    def topology_chain(self, upto: int) -> list[tuple] | None:
        """[(hexes, node_parent, refined, cut_faces)] of topologies 1..``upto``, in order: the changes a resumed
        run makes again (simulate.cut_stepper.replayed; None: a file written before the parent maps were kept)."""
        top = self.f.get("topologies")
        chain = []
        for k in range(1, upto + 1):
            g = top[str(k)] if top is not None and str(k) in top else None
            if g is None or "node_parent" not in g:
                return None
            chain.append((g["hexes"][()], g["node_parent"][()],
                          g["refined"][()] if "refined" in g else np.zeros(0, np.int64),
                          g["cut_faces"][()] if "cut_faces" in g else np.zeros((0, 2), np.int64)))
        return chain

    @staticmethod
    def _append(d, value) -> None:
        k = d.shape[0]
        d.resize(k + 1, axis=0)
        d[k] = value

    def _truncate(self, step: int, topology: int = 0) -> None:
        """Back to the checkpoint at ``step`` of topology ``topology``: later outputs, series rows, topologies
        and topology events go."""
        if "topologies" in self.f:
            top = self.f["topologies"]
            for name in [n for n in top if int(n) > topology]:
                del top[name]
            if len(top):
                self._d = {k: v for k, v in top[str(len(top))]["fields"].items()}
        groups = [self.f["fields"]] + ([self.f["topologies"][n]["fields"] for n in self.f["topologies"]]
                                       if "topologies" in self.f else [])
        for g in groups:
            keep_f = int(np.count_nonzero(g["step"][()] <= step))
            for d in g.values():
                d.resize(keep_f, axis=0)
        keep_s = int(np.count_nonzero(self._s["step"][()] <= step))
        for d in self._s.values():
            d.resize(keep_s, axis=0)
        if self._events is not None:  # event k made topology k
            for d in self._events.values():
                d.resize(min(topology, d.shape[0]), axis=0)

    @_deferring_signals
    def add_output(
        self,
        step: int,
        time: float,
        u,
        v,
        stress,
        von_mises,
        external_work: float,
        guess,
        efg_correction=None,
        prescribed_work: float = 0.0,
        precision_rung: int = 0,
        coupling: dict | None = None,
        topology: tuple | None = None,
    ) -> None:
        for name, value in (
            ("step", step),
            ("time", time),
            ("displacement", u),
            ("velocity", v),
            ("stress", stress),
            ("von_mises", von_mises),
        ):
            self._append(self._d[name], value)
        if "efg_correction" in self._d:
            self._append(self._d["efg_correction"], np.zeros_like(u) if efg_correction is None else efg_correction)
        self.write_checkpoint(step, time, external_work, u, v, guess, prescribed_work, precision_rung, coupling,
                              topology)

    @_deferring_signals
    def write_checkpoint(
        self,
        step: int,
        time: float,
        external_work: float,
        u,
        v,
        guess,
        prescribed_work: float = 0.0,
        precision_rung: int = 0,
        coupling: dict | None = None,
        topology: tuple | None = None,
    ) -> None:
        """Replace the checkpoint: the state a resumed run starts from (``topology``: a cutting run's
        (index, hexes, origin))."""
        self.f.flush()  # the results up to this step are on disk (whole) before the checkpoint that points at them
        buf = io.BytesIO()
        with h5py.File(buf, "w") as f:  # built in memory: HDF5 itself never meets a failing disk
            c = f.create_group("checkpoint")
            c.create_dataset("u", data=np.asarray(u, dtype=np.float64))
            c.create_dataset("v", data=np.asarray(v, dtype=np.float64))
            c.create_dataset("guess", data=np.asarray(guess, dtype=np.float64))
            c.attrs["step"], c.attrs["time"], c.attrs["external_work"] = int(step), float(time), float(external_work)
            c.attrs["prescribed_work"] = float(prescribed_work)
            c.attrs["precision_rung"] = int(precision_rung)
            for name, value in (coupling or {}).items():
                c.create_dataset(f"coupling/{name}", data=np.asarray(value, dtype=np.float64))
            if topology is not None:
                c.attrs["topology"] = int(topology[0])
                c.create_dataset("topology/hexes", data=np.asarray(topology[1], np.int32))
                c.create_dataset("topology/origin", data=np.asarray(topology[2], np.int64))
        _replace_synced(self.checkpoint_path, buf.getbuffer())

    @_deferring_signals
    def add_step(self, stats: StepStats) -> None:
        row = asdict(stats)
        for name in SERIES_FIELDS:
            self._append(self._s[name], row[name])

    def checkpoint(self) -> Checkpoint:
        """The checkpoint to resume from (its file is always complete)."""
        with h5py.File(self.checkpoint_path, "r") as f:
            return _checkpoint_of(f["checkpoint"])

    @_deferring_signals
    def close_partial(self) -> None:
        """Close after a stop: the file stays where it is, for --resume from its checkpoint. After a failed
        write nothing more reaches the disk (the file keeps its last complete flush)."""
        self._io.hold = True  # HDF5 closing never meets a failing disk (see JournaledFile)
        try:
            self.f.close()
        finally:
            self._io.close(commit=self._io.error is None)

    @_deferring_signals
    def close(self, attrs: dict) -> None:
        for k, v in attrs.items():
            self.f.attrs[k] = v
        self.f.attrs["complete"] = True
        self.f.flush()  # a failure here leaves HDF5's file open and whole: close_partial closes it
        self._io.hold = True
        self.f.close()
        self._io.close()


def _checkpoint_of(c) -> Checkpoint:
    return Checkpoint(
        step=int(c.attrs["step"]),
        time=float(c.attrs["time"]),
        external_work=float(c.attrs["external_work"]),
        u=c["u"][()],
        v=c["v"][()],
        guess=c["guess"][()],
        prescribed_work=float(c.attrs.get("prescribed_work", 0.0)),
        precision_rung=int(c.attrs["precision_rung"]) if "precision_rung" in c.attrs else None,
        coupling={k: v[()] for k, v in c["coupling"].items()} if "coupling" in c else None,
        topology=(int(c.attrs["topology"]), c["topology/hexes"][()], c["topology/origin"][()])
        if "topology" in c else None,
    )


def _replace_synced(path: Path, data) -> None:
    """``data`` becomes ``path`` whole: written to a temporary beside it, synced, renamed over it (the
    previous file stays the valid one until the rename), the folder synced."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        write_synced(tmp, data)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise
    fsync_dir(path.parent)


_JOURNAL_MAGIC = b"hexcut-journal-1"
_Q = struct.Struct("<Q")


class JournaledFile:
    """The file object HDF5 writes ``results.h5.partial`` through (h5py's file-object driver: seek, tell,
    read, write, truncate, flush). Writes stay in memory until ``flush()``, which commits them all or none:

    1. the bytes past the file's end go first; if that fails (a full disk) the file is cut back to its old
       size: as it was;
    2. the bytes that overwrite the file (HDF5's metadata) go to ``NAME.journal``, with a checksum, and only
       then into the file; the journal is removed once they are in. A kill or an I/O error between leaves a
       complete journal, which the next open replays (:func:`recover_journal`); a torn journal is dropped
       (the file was not touched yet).

    HDF5 must never see a write fail while it closes a file: it then leaves the file half closed and the
    interpreter crashes as its objects are freed (a segfault, exit 139; h5py issue 914). So the writer
    flushes first (a failure there is an ordinary exception), then sets ``hold``: what HDF5 writes while
    closing stays in memory, and ``close()`` commits it after HDF5 let go. After a failed commit nothing more
    reaches the disk, and the file keeps its last complete flush.
    A kill or a failed write loses nothing; a power cut may (the journal is synced, the file's data is not)."""

    def __init__(self, path: Path, create: bool):
        self.path = Path(path)
        self.journal = journal_of(self.path)
        if create:
            self.journal.unlink(missing_ok=True)  # a discarded run's journal must not be replayed on this file
            self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        else:
            recover_journal(self.path)
            self.fd = os.open(self.path, os.O_RDWR)
        self.disk_size = os.fstat(self.fd).st_size  #: the file's size at the last commit
        self.size = self.disk_size  #: the size HDF5 sees
        self.low = self.disk_size  #: bytes on disk from here on are gone (a truncate since the last commit)
        self.pending: list = []  #: (offset, bytes) in the order written
        self._index: dict = {}  #: (offset, length) -> its place in pending: a block written again replaces it
        self.pos = 0
        self.error: BaseException | None = None  #: the commit that failed; from then on writes are dropped
        self.hold = False  #: HDF5 is closing the file: flush() keeps what it wrote for close() to commit

    # --- the file-object interface h5py's driver uses
    def seek(self, offset: int, whence: int = 0) -> int:
        self.pos = offset if whence == 0 else self.pos + offset if whence == 1 else self.size + offset
        return self.pos

    def tell(self) -> int:
        return self.pos

    def readable(self) -> bool:
        return True

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def read(self, n: int = -1) -> bytes:
        start = self.pos
        end = self.size if n is None or n < 0 else min(self.size, start + n)
        if end <= start:
            return b""
        buf = bytearray(end - start)
        on_disk = min(end, self.low, self.disk_size)
        if on_disk > start:
            got = os.pread(self.fd, on_disk - start, start)
            buf[: len(got)] = got
        for entry in self.pending:
            if entry is None:
                continue
            off, data = entry
            lo, hi = max(off, start), min(off + len(data), end)
            if lo < hi:
                buf[lo - start : hi - start] = data[lo - off : hi - off]
        self.pos = end
        return bytes(buf)

    def write(self, b) -> int:
        n = len(b)
        if self.error is None and n:
            data = bytes(b)
            key = (self.pos, n)
            if key in self._index:
                self.pending[self._index[key]] = None
            self._index[key] = len(self.pending)
            self.pending.append((self.pos, data))
            self.size = max(self.size, self.pos + n)
        self.pos += n
        return n

    def truncate(self, size: int | None = None) -> int:
        size = self.pos if size is None else int(size)
        if self.error is None:
            if size < self.size:
                self.low = min(self.low, size)
                kept = [(o, d[: size - o]) for o, d in (e for e in self.pending if e is not None) if o < size]
                self.pending, self._index = kept, {(o, len(d)): i for i, (o, d) in enumerate(kept)}
            self.size = size
        return size

    def flush(self) -> None:
        if self.error is not None or self.hold:
            return
        self.commit()

    def commit(self) -> None:
        if self.error is not None:
            return
        if not any(e is not None for e in self.pending) and self.size == self.disk_size and self.low >= self.disk_size:
            return
        try:
            with named(self.path):
                self._commit()
        except BaseException as exc:
            self.error = exc
            self.pending, self._index = [], {}
            raise

    def close(self, commit: bool = True) -> None:
        """Commit what HDF5 wrote since its last flush (it truncates after flushing), then close (once)."""
        if self.fd < 0:
            return
        try:
            if commit:
                self.commit()
        finally:
            os.close(self.fd)
            self.fd = -1

    # --- the commit
    def _commit(self) -> None:
        disk, low = self.disk_size, self.low
        appends, overwrites = [], []
        for entry in self.pending:
            if entry is None:
                continue
            off, data = entry
            if low < disk or off + len(data) <= disk:  # a truncate into the file: all of it goes by the journal
                overwrites.append((off, data))
            elif off >= disk:
                appends.append((off, data))
            else:
                overwrites.append((off, data[: disk - off]))
                appends.append((disk, data[disk - off :]))
        try:
            for off, data in appends:
                _pwrite_all(self.fd, data, off)
        except BaseException:
            try:
                os.ftruncate(self.fd, disk)
            except OSError:
                pass
            raise
        if overwrites or low < disk:
            record = _journal_record(disk, low, self.size, overwrites)
            try:
                write_synced(self.journal, record)
            except BaseException:
                try:
                    self.journal.unlink(missing_ok=True)
                    os.ftruncate(self.fd, disk)
                except OSError:
                    pass
                raise
            _apply(self.fd, low if low < disk else None, overwrites, self.size)
            self.journal.unlink()
        elif os.fstat(self.fd).st_size != self.size:
            os.ftruncate(self.fd, self.size)
        self.disk_size = self.low = self.size
        self.pending, self._index = [], {}


def journal_of(path: Path) -> Path:
    return Path(path).with_name(Path(path).name + ".journal")


def _pwrite_all(fd: int, data: bytes, offset: int) -> None:
    view = memoryview(data)
    while view:
        n = os.pwrite(fd, view, offset)
        view, offset = view[n:], offset + n


def _journal_record(base: int, low: int, size: int, writes: list) -> bytes:
    parts = [_JOURNAL_MAGIC, _Q.pack(base), _Q.pack(low), _Q.pack(size), _Q.pack(len(writes))]
    for off, data in writes:
        parts += [_Q.pack(off), _Q.pack(len(data)), data]
    body = b"".join(parts)
    return body + hashlib.sha256(body).digest()


def _apply(fd: int, cut: int | None, writes: list, size: int) -> None:
    if cut is not None:
        os.ftruncate(fd, cut)
    for off, data in writes:
        _pwrite_all(fd, data, off)
    if os.fstat(fd).st_size != size:
        os.ftruncate(fd, size)


def recover_journal(path: Path) -> bool:
    """Finish a commit a stop interrupted: replay a complete journal onto ``path``, drop a torn one (its
    commit never touched the file). True when one was replayed."""
    journal = journal_of(path)
    if not journal.is_file():
        return False
    with named(journal):
        raw = journal.read_bytes()
    body, digest = raw[:-32], raw[-32:]
    if (
        len(raw) < 32 + len(_JOURNAL_MAGIC) + 32
        or not body.startswith(_JOURNAL_MAGIC)
        or hashlib.sha256(body).digest() != digest
    ):
        journal.unlink()
        return False
    at = len(_JOURNAL_MAGIC)
    base, low, size, count = (_Q.unpack_from(body, at + 8 * i)[0] for i in range(4))
    at += 32
    writes = []
    for _ in range(count):
        off, n = _Q.unpack_from(body, at)[0], _Q.unpack_from(body, at + 8)[0]
        writes.append((off, body[at + 16 : at + 16 + n]))
        at += 16 + n
    with named(path):
        fd = os.open(path, os.O_RDWR)
        try:
            _apply(fd, low if low < base else None, writes, size)
        finally:
            os.close(fd)
    journal.unlink()
    return True


def partial_digest(path: Path, checkpoint_path: Path | None = None) -> str | None:
    """resume_digest of a partial results file that has a checkpoint to resume from (None otherwise:
    no checkpoint file, or either file unreadable). An interrupted commit is finished first."""
    path = Path(path)
    checkpoint_path = Path(checkpoint_path) if checkpoint_path is not None else path.with_name("results.checkpoint.h5")
    if not checkpoint_path.is_file():
        return None
    recover_journal(path)  # an I/O error here is the environment's: it goes up
    try:
        with h5py.File(checkpoint_path, "r") as c:
            if "checkpoint" not in c:
                return None
        with h5py.File(path, "r") as f:
            d = f.attrs.get("resume_digest")
            return d.decode() if isinstance(d, bytes) else d
    except Exception:
        return None
