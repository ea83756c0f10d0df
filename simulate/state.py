"""The run's per-node and per-element device arrays, owned in one place, grown by parent maps.

A :class:`DeviceState` holds every array of a simulation that is one entry per node or per element and
outlives a step (displacement, velocity, forces, the PCG's warm start, snapshots, element energies), by name.
When a cut adds nodes or elements, :meth:`DeviceState.grow` makes each array its new length from the parent
maps: entry i of the grown array is the old entry ``parent[i]`` (a clone inherits its parent's displacement
and velocity) or zero, as the array was declared. Existing entries keep their index, so the new ones are
appended: a node or element id stays valid across a topology change.

The arrays are replaced, not resized (a Warp array has a fixed length): whoever holds an array, an operator, a
PCG's buffers or a captured CUDA graph, rebuilds from the state after a growth. ``generation`` counts the
growths, and the callbacks of :meth:`DeviceState.on_growth` run after each one. What is derived from the
topology (element tables, node incidence, constraints, the multigrid hierarchy) is not state: its owners make
it again from the new discretisation.

A cut grows a run's state this way: :meth:`DeviceState.grown` makes the grown state as a new object, on the
device (each array gathered by its parent map, nothing through the host), and the simulation of the cut model
takes it over (Simulation.continued_after_cut); the state before stays as it was.

Simulation reads its arrays through :class:`StateArray` descriptors, so ``sim.u`` is always the state's
current array, also after a growth.
"""

from __future__ import annotations

import inspect
import weakref
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import warp as wp

KINDS = ("node", "element")
GROWTH = ("inherit", "zero")


@dataclass(frozen=True)
class Field:
    """What the state knows of one array: one entry per ``kind``, and what a new entry starts as."""

    name: str
    kind: str  #: KINDS
    dtype: type  #: the Warp dtype (wp.vec3d, wp.float64, ...)
    on_growth: str  #: GROWTH: "inherit" the parent's value, or "zero"


class DeviceState:
    """``state.add("u", "node", wp.vec3d)`` declares an array; ``state["u"]`` is it; ``state.grow(...)`` grows all.

    ``n_nodes``, ``n_elements``: the current counts every array of that kind has."""

    def __init__(self, device, n_nodes: int, n_elements: int):
        self.device = wp.get_device(device)
        self.n_nodes, self.n_elements = int(n_nodes), int(n_elements)
        self.generation = 0  #: how many growths this state has had
        self._fields: dict[str, Field] = {}
        self._arrays: dict[str, wp.array] = {}
        self._listeners: list = []  # callbacks; an object's method held weakly (weakref.WeakMethod)

    def count(self, kind: str) -> int:
        if kind not in KINDS:
            raise ValueError(f"kind {kind!r}: expected one of {', '.join(KINDS)}")
        return self.n_nodes if kind == "node" else self.n_elements

    def add(self, name: str, kind: str, dtype, values: np.ndarray | None = None,
            on_growth: str = "zero", fill: float | None = None) -> wp.array:
        """Declare ``name`` (zeros, ``values`` with one row per node or element, or every component ``fill``,
        filled on the device) and return its array."""
        if name in self._fields:
            raise ValueError(f"state array {name!r} is declared twice")
        if on_growth not in GROWTH:
            raise ValueError(f"on_growth {on_growth!r}: expected one of {', '.join(GROWTH)}")
        n = self.count(kind)
        if values is not None and fill is not None:
            raise ValueError(f"state array {name!r}: values or fill, not both")
        if fill is not None:
            array = wp.full(n, float(fill), dtype=dtype, device=self.device)
        elif values is None:
            array = wp.zeros(n, dtype=dtype, device=self.device)
        else:
            values = np.asarray(values)
            if values.shape[0] != n:
                raise ValueError(f"state array {name!r}: {values.shape[0]} rows for {n} {kind}s")
            scalar = wp.dtype_to_numpy(getattr(dtype, "_wp_scalar_type_", dtype))
            array = wp.array(np.ascontiguousarray(values, dtype=scalar), dtype=dtype, device=self.device)
        self._fields[name] = Field(name, kind, dtype, on_growth)
        self._arrays[name] = array
        return array

    def ensure(self, name: str, kind: str, dtype, values: np.ndarray | None = None,
               on_growth: str = "zero", fill: float | None = None) -> wp.array:
        """:meth:`add`, unless ``name`` is declared so already (a state grown from a run before): then its array,
        as it stands (``values`` are only the start of a new array)."""
        field = self._fields.get(name)
        if field is None:
            return self.add(name, kind, dtype, values, on_growth, fill)
        if (field.kind, field.dtype, field.on_growth) != (kind, dtype, on_growth):
            raise ValueError(f"state array {name!r} is declared as {field.kind} {field.dtype} {field.on_growth}, "
                             f"asked for as {kind} {dtype} {on_growth}")
        return self._arrays[name]

    def __getitem__(self, name: str) -> wp.array:
        return self._arrays[name]

    def __contains__(self, name: str) -> bool:
        return name in self._arrays

    def fields(self, kind: str | None = None) -> tuple[Field, ...]:
        return tuple(f for f in self._fields.values() if kind is None or f.kind == kind)

    def on_growth(self, callback: Callable[[DeviceState], None]) -> None:
        """Call ``callback(state)`` after every growth (to rebuild what held the old arrays). An object's method
        is held weakly: the state does not keep its owner alive (a Simulation that owns its state would otherwise
        sit in a reference cycle, freed only by the collector, at a moment of its choosing)."""
        self._listeners.append(weakref.WeakMethod(callback) if inspect.ismethod(callback) else callback)

    def grown(self, node_parent: np.ndarray, element_parent: np.ndarray) -> DeviceState:
        """A new state with every array the length of its parent map: entry i is the old entry ``parent[i]``, or
        zero for an appended entry of a "zero" array; this state is left as it was (and no callback runs).

        A parent map starts with the identity over the current entries (they keep their ids) and names an
        existing entry for each appended one; anything else is a ValueError."""
        maps = {"node": _checked_parents(node_parent, self.n_nodes, "node_parent"),
                "element": _checked_parents(element_parent, self.n_elements, "element_parent")}
        out = DeviceState(self.device, maps["node"].size, maps["element"].size)
        out.generation = self.generation + 1
        # only the appended entries' parents go to the device: the kept entries are one contiguous copy
        appended = {kind: wp.array(parent[self.count(kind):].astype(np.int32), dtype=wp.int32, device=self.device)
                    for kind, parent in maps.items() if parent.size > self.count(kind)}
        for name, field in self._fields.items():
            old = self._arrays[name]
            new = wp.empty(maps[field.kind].size, dtype=field.dtype, device=self.device)
            n_old = old.shape[0]
            wp.copy(new, old, count=n_old)
            if new.shape[0] > n_old:
                if field.on_growth == "inherit":
                    wp.copy(new[n_old:], old[appended[field.kind]])  # Warp's indexed view: a gather on the device
                else:
                    new[n_old:].zero_()
            out._fields[name] = field
            out._arrays[name] = new
        return out

    def grow(self, node_parent: np.ndarray, element_parent: np.ndarray) -> None:
        """:meth:`grown` in place: this state takes the grown arrays and counts, then the callbacks run."""
        grown = self.grown(node_parent, element_parent)
        self._arrays = grown._arrays
        self.n_nodes, self.n_elements, self.generation = grown.n_nodes, grown.n_elements, grown.generation
        for listener in list(self._listeners):
            callback = listener() if isinstance(listener, weakref.WeakMethod) else listener
            if callback is None:  # its object is gone
                self._listeners.remove(listener)
            else:
                callback(self)


def _checked_parents(parent: np.ndarray, n_old: int, what: str) -> np.ndarray:
    parent = np.asarray(parent)
    if parent.ndim != 1 or not np.issubdtype(parent.dtype, np.integer):
        raise ValueError(f"{what}: a 1-D integer array, got shape {parent.shape} of {parent.dtype}")
    if parent.size < n_old or np.any(parent[:n_old] != np.arange(n_old)):
        raise ValueError(f"{what}: must start with the identity over the {n_old} current entries")
    added = parent[n_old:]
    if added.size and (added.min() < 0 or added.max() >= n_old):
        raise ValueError(f"{what}: an appended entry's parent must be one of the {n_old} current entries")
    return parent.astype(np.int64)


class StateArray:
    """A class attribute that reads the owner's ``state[name]`` (the current array, also after a growth)."""

    def __init__(self, name: str, optional: bool = False):
        self.name, self.optional = name, optional  # optional: None where the state does not have it

    def __set_name__(self, owner, attribute: str):
        self.attribute = attribute

    def __get__(self, obj, objtype=None):
        if obj is None:
            return self
        if self.optional and self.name not in obj.state:
            return None
        return obj.state[self.name]

    def __set__(self, obj, value):  # a data descriptor: an assignment would hide the state's array
        raise AttributeError(f"{self.attribute} is the state's array {self.name!r}: assign into it (.assign, "
                             "wp.copy), or grow the state")
