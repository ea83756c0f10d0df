"""The stages, as functions of explicit paths: preprocess -> volume.h5, mesh -> model.h5,
simulate -> results.h5, post -> VTU/PNG/report.

    runs/<scene>/volume.h5        preprocess stage (labels, index-to-world, segments; preprocess.volume)
    runs/<scene>/preprocess.json  preprocess stage (input hash, every operation and what it changed)
    runs/<scene>/model.h5      mesh stage      (nodes, hexes, materials, levels; simulate.model)
    runs/<scene>/results.h5    simulate stage  (full time series; simulate.results)
    runs/<scene>/post/         post stage      (step_NNNNN.vtu + results.pvd or results.vtkhdf, results.xdmf(2),
                                                von_mises.png, energy.png)
    runs/<scene>/report.json   post stage      (per-step times, CG iterations, residuals, energies)

Each stage skips its work when its artifact's stored digest matches its inputs (pipeline.artifacts).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline import __version__, stop
from pipeline.artifacts import digest, hdf5_image, stored_digest, unlink_quietly, write_file, write_hdf5, write_json
from pipeline.errors import InputError
from pipeline.pieces import check_pieces
from pipeline.scene import Scene
from preprocess.volume import Volume, file_sha256, make_volume, read_volume, write_volume

Log = Callable[[str], None]


class SimulationFailed(RuntimeError):
    """The run itself broke down (e.g. diverged); exit code 1 with this one-line message."""


def run_dir(scene: Scene, out: Path | None = None) -> Path:
    return Path(out) if out is not None else Path("runs") / scene.name


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, timeout=5).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


# ------------------------------------------------------------------------------------------- mesh
def load_volume(scene: Scene) -> Volume:
    spec = scene.volume
    if spec.phantom is not None:
        from workflows.phantoms import PHANTOMS

        fn = PHANTOMS[spec.phantom]
        labels = fn(spec.size) if spec.size is not None else fn()
        from preprocess.volume import UNITS

        scale = UNITS[spec.unit or "m"]
        return make_volume(labels, np.asarray(spec.spacing) * scale,
                           None if spec.origin is None else np.asarray(spec.origin) * scale, spec.direction,
                           path=scene.path,
                           provenance={"source": f"phantom:{spec.phantom}", "size": list(labels.shape),
                                       "unit": spec.unit or "m", "unit_source": "volume.unit" if spec.unit
                                       else "none: metres"})
    return read_volume(spec.path, spec.spacing, spec.origin, spec.direction, unit=spec.unit)


def preprocess_digest(scene: Scene) -> str:
    spec = scene.volume
    source = file_sha256(spec.path) if spec.path is not None and spec.path.is_file() else "phantom"
    # materials' properties do not change the labels: only which labels are materials does
    material_labels = sorted(m.label for m in scene.materials)
    # remove_unheld keeps the pieces the boundary touches: then the labels depend on the boundary too
    from preprocess.operations import RemoveUnheld

    held = ("boundary",) if any(isinstance(op, RemoveUnheld) for op in scene.preprocess) else ()
    # "resample spacing: volume unit": resample's spacing was read in metres before; old outputs are stale
    return digest("preprocess", scene.section_digest("volume", "preprocess", "unknown_labels", *held), source,
                  str(material_labels), str(sorted(scene.void_labels)), "resample spacing: volume unit")


def preprocess_stage(scene: Scene, out_dir: Path, force: bool = False, log: Log = print) -> Path:
    """Read the scene's volume, apply its ``preprocess:`` operations, check labels against materials,
    write ``volume.h5`` and ``preprocess.json`` (provenance)."""
    from preprocess.cleanup import label_counts
    from preprocess.operations import Drop, apply_operations

    target = out_dir / "volume.h5"
    if scene.volume.path is not None and not scene.volume.path.is_file():
        raise InputError(scene.volume.path, "volume.path", "file not found")
    # the source is hashed for the up-to-date check only where there is an output to compare with: a file the
    # reader refuses from its header (2e9 voxels) is refused without reading it whole
    if not force and target.is_file() and stored_digest(target) == preprocess_digest(scene):
        log(f"preprocess: {target} is up to date")
        return target
    t0 = time.perf_counter()
    vol = load_volume(scene)
    want = preprocess_digest(scene)
    source = scene.volume.path or scene.path
    seconds_read = time.perf_counter() - t0
    if scene.volume.path is not None and scene.volume.unit is None and not vol.provenance.get("unit_declared_by_file"):
        extent = np.abs(vol.direction * (vol.spacing * np.array(vol.labels.shape))).sum(axis=1)
        from preprocess.operations import Resample

        spaced = [f"preprocess[{i}].resample spacing {op.spacing:g}" for i, op in enumerate(scene.preprocess)
                  if isinstance(op, Resample) and op.spacing is not None and op.unit is None]
        also = f"; {', '.join(spaced)} is read in metres too" if spaced else ""
        log(f"preprocess: note: {source} declares no length unit: read as metres, so the volume spans "
            f"{' x '.join(f'{x:.3g}' for x in extent)} m{also}; give volume.unit (mm, um) if that is wrong")
    record_in = {**vol.provenance, "shape": list(vol.labels.shape), "spacing": vol.spacing.tolist(),
                 "origin": vol.origin.tolist(), "direction": vol.direction.tolist(), "space": vol.space,
                 "segments": [s.__dict__ for s in vol.segments], "label_counts": label_counts(vol.labels),
                 "seconds": round(seconds_read, 4)}
    vol, records = apply_operations(vol, scene.preprocess, scene.void_labels, scene.path, log,
                                    materials={m.label: m.name for m in scene.materials})
    known = {m.label for m in scene.materials}
    present = set(np.unique(vol.labels).tolist()) - scene.void_labels
    unknown = sorted(present - known)
    if unknown and scene.unknown_labels == "error":
        listed = ", ".join(map(str, unknown[:20])) + (f" and {len(unknown) - 20} more" if len(unknown) > 20 else "")
        one = len(unknown) == 1
        raise InputError(scene.path, "materials",
                         f"{'label' if one else f'{len(unknown)} labels'} {listed} occur{'s' if one else ''} in "
                         f"{source} but {'has' if one else 'have'} no material (add {'it' if one else 'them'}, "
                         f"list {'it' if one else 'them'} in void_labels, or set unknown_labels: void)")
    if unknown:
        vol, more = apply_operations(vol, (Drop(labels=tuple(unknown)),), scene.void_labels, scene.path, log,
                                     where="unknown_labels: void")
        more[0]["operation"] = "unknown_labels: void"
        records += more
    if not (set(np.unique(vol.labels).tolist()) - scene.void_labels):
        raise InputError(source, "labels", "every voxel is void: nothing to simulate")
    absent = sorted(known - present)
    for label in absent:
        log(f"preprocess: material label {label} does not occur in the volume")
    provenance = {
        "hexcut_version": __version__, "git_commit": git_commit(), "inputs_digest": want,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "scene": str(scene.path), "input": record_in, "operations": records,
        "materials": {str(m.label): m.name for m in scene.materials}, "void_labels": sorted(scene.void_labels),
        "materials_absent": absent,
        "output": {"shape": list(vol.labels.shape), "spacing": vol.spacing.tolist(), "origin": vol.origin.tolist(),
                   "direction": vol.direction.tolist(), "index_to_world": vol.affine().tolist(),
                   "label_counts": label_counts(vol.labels)},
    }
    image = hdf5_image(lambda f: write_volume(f, vol, {"inputs_digest": want,
                                                       "provenance": json.dumps(provenance, default=str)}))
    write_json(out_dir / "preprocess.json", provenance)
    try:
        write_file(target, image)  # volume.h5 last: its digest says the stage is complete
    except BaseException:
        unlink_quietly(out_dir / "preprocess.json")  # it would describe a volume.h5 that is not there
        raise
    log(f"preprocess: {'x'.join(map(str, vol.labels.shape))} voxels, {len(records)} operations -> {target}")
    return target


def mesh_digest(scene: Scene, volume_digest: str | None) -> str:
    # an octree refines where boundary conditions act and where blades pass, so it also depends on them
    # (and refined below the voxel, along the blades)
    below = scene.cutting.refine_below_voxel > 0
    regions = scene.section_digest("boundary", "loads", "blades") if scene.mesh.max_level > 0 or below else ""
    return digest("mesh", str(volume_digest), scene.section_digest("materials", "mesh", "cutting"),
                  str(sorted(scene.void_labels)), str(scene.materials), regions)


def mesh_stage(scene: Scene, out_dir: Path, force: bool = False, log: Log = print) -> Path:
    from simulate.model import Model, write_model
    from simulate.voxel_mesh import voxel_hex_mesh

    volume_path = out_dir / "volume.h5"
    target = out_dir / "model.h5"
    volume_digest = stored_digest(volume_path)
    if volume_digest is None:
        raise InputError(volume_path, "volume.h5", "missing or incomplete: run `hexcut preprocess` first")
    if volume_digest != preprocess_digest(scene):
        raise InputError(volume_path, "volume.h5", "out of date for this scene: run `hexcut preprocess` "
                         "(or `hexcut run`)")
    want = mesh_digest(scene, volume_digest)
    if scene.mesh.element == "hex8":
        for m in scene.materials:
            if m.nu >= 0.45:  # full integration locks volumetrically (benchmarks/RESULTS.md, bench_locking)
                log(f"mesh: note: material '{m.name}' has nu {m.nu:g}: plain hex8 locks (tip deflection "
                    "-18% at nu 0.49 in benchmarks/RESULTS.md); use mesh.element: hex8-bbar")
    if not force and stored_digest(target) == want:
        log(f"mesh: {target} is up to date")
        return target
    vol = read_volume(volume_path)
    label_to_material = {m.label: i for i, m in enumerate(scene.materials)}
    constraints, domains = None, {}
    if scene.mesh.max_level == 0:
        try:
            mesh = voxel_hex_mesh(vol.labels, vol.spacing, vol.origin, vol.direction, label_to_material,
                                  scene.void_labels, scene.mesh.coarsen)
        except ValueError as exc:  # no solid block left: a thin object coarsened away
            raise InputError(scene.path, "mesh.coarsen", f"{exc} after coarsening {tuple(vol.labels.shape)} "
                             f"voxels by {scene.mesh.coarsen} (blocks take their majority label)") from None
    else:
        mesh, constraints, domains = _octree_mesh(scene, vol, label_to_material, log)
    meta = {"hexcut_version": __version__, "inputs_digest": want, "voxel_spacing": vol.spacing,
            "origin": vol.origin, "direction": vol.direction, "index_to_world": vol.affine(), "space": vol.space,
            "coarsen": scene.mesh.coarsen, "volume_source": str(scene.volume.path or scene.volume.phantom),
            "volume_shape": np.array(vol.labels.shape)}
    extra = {"constraints": constraints} if constraints is not None else {}
    model = Model(mesh=mesh, materials=scene.materials, metadata=meta, domains=domains, element=scene.mesh.element,
                  **extra)
    if scene.cutting.refine_below_voxel:
        model = _below_voxel(scene, vol, model, log)
        mesh = model.mesh
    write_hdf5(target, lambda f: write_model(f, model))
    log(f"mesh: {mesh.n_elements} hexahedra, {mesh.n_nodes} nodes -> {target}")
    if scene.blades:
        from simulate.blades import misses

        lo, hi = mesh.nodes.min(axis=0), mesh.nodes.max(axis=0)
        for blade in scene.blades:
            if misses(blade, lo, hi):
                log(f"mesh: warning: blade {blade.name!r} never meets the object (it spans "
                    f"{np.round(lo, 6).tolist()}..{np.round(hi, 6).tolist()} m): it will cut nothing")
    return target


def _block_grid(vol: Volume, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(origin, spacing) of the grid of ``vol``'s blocks of k^3 voxels (mesh.coarsen): block (0, 0, 0)'s centre
    and the block's edges."""
    return vol.origin + vol.direction @ (0.5 * (k - 1) * vol.spacing), vol.spacing * k


#: voxels on each side of a blade's path split below the voxel ahead (cutting.refine_below_voxel, with
#: mesh.blade_refinement: ahead; the rest of the way is split on contact)
BELOW_VOXEL_MARGIN_VOXELS = 1


def _below_voxel(scene: Scene, vol: Volume, model, log: Log):
    """``model`` on a lattice cutting.refine_below_voxel levels below the voxel (simulate.refinement.subdivided),
    with the elements along the blades' scripted paths split to that level (mesh.blade_refinement: ahead)."""
    from simulate.blades import swept_voxels
    from simulate.refinement import elements_in_cells, refine, subdivided

    k = scene.cutting.refine_below_voxel
    along = np.zeros(0, np.int64)
    if scene.mesh.blade_refinement == "ahead":
        shape = tuple(-(-n // scene.mesh.coarsen) for n in vol.labels.shape)  # the mesh's cells: blocks of voxels
        origin, spacing = _block_grid(vol, scene.mesh.coarsen)
        path = np.zeros(shape, bool)
        for blade in scene.blades:
            path |= swept_voxels(blade, shape, origin, spacing, vol.direction, margin=BELOW_VOXEL_MARGIN_VOXELS)
        along = elements_in_cells(model.mesh, path)
    fine = subdivided(model, k)
    if along.size:
        fine = refine(fine, along).model
    log(f"mesh: {k} levels below the voxel along the blades: {along.size} elements split ahead, "
        f"{fine.mesh.n_elements} elements")
    return fine


#: voxels kept at level 0 on each side of a blade's path (the body moves under the blade; a cut that still
#: meets a coarse element is refused by simulate.cut_stepper)
BLADE_MARGIN_VOXELS = 2


def _octree_mesh(scene: Scene, vol: Volume, label_to_material: dict, log: Log):
    """Sub-domains and a 2:1 balanced octree per sub-domain (simulate.octree), with refine regions:
    the scene's boxes, the boxes of its fixed/displaced/loaded selections and the voxels along its blades' paths
    (mesh.blade_refinement: ahead)."""
    from simulate.octree import OctreeError, octree_hex_mesh
    from simulate.voxel_mesh import block_majority_labels

    k = scene.mesh.coarsen
    void_fill = min(scene.void_labels) if scene.void_labels else -1
    labels = block_majority_labels(vol.labels, k, void_fill)
    origin, spacing = _block_grid(vol, k)
    if not np.any(~np.isin(labels, list(scene.void_labels))):  # a thin object coarsened away
        raise InputError(scene.path, "mesh.coarsen", f"no solid voxels: every voxel is void after coarsening "
                         f"{tuple(vol.labels.shape)} voxels by {k} (blocks take their majority label)")
    # material index per voxel by a sorted search of the scene's labels, in chunks: nothing sized by the
    # label values (a label of 2^31 - 1 once made a dense lookup table of 8 GiB) or by more than the volume
    keys = np.array(sorted(label_to_material), dtype=np.int64)
    values = np.array([label_to_material[int(key)] for key in keys], dtype=np.int32)
    material_of_voxel = np.full(labels.shape, -1, dtype=np.int32)
    flat_labels, flat_material = labels.reshape(-1), material_of_voxel.reshape(-1)
    chunk = 1 << 22
    for lo in range(0, flat_labels.size if keys.size else 0, chunk):
        part = flat_labels[lo:lo + chunk]
        pos = np.minimum(np.searchsorted(keys, part), keys.size - 1)
        flat_material[lo:lo + part.size] = np.where(keys[pos] == part, values[pos], -1)
    boxes = list(scene.mesh.refine)
    bc = scene.boundary
    for sel in [c.selection for c in bc.constraints] + [t.selection for t in bc.tractions]:
        if sel.box is not None:
            boxes.append(sel.box)
    refine = None
    if scene.blades and scene.mesh.blade_refinement == "ahead":
        # a cut meets only level-0 elements: keep the blades' scripted paths at the finest level (what the
        # deformed body brings into a blade's way beyond the margin is refined during the run)
        from simulate.blades import swept_voxels

        refine = np.zeros(labels.shape, bool)
        for blade in scene.blades:
            refine |= swept_voxels(blade, labels.shape, origin, spacing, vol.direction, margin=BLADE_MARGIN_VOXELS)
    if boxes:
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in labels.shape], indexing="ij"), -1).reshape(-1, 3)
        centres = origin + (idx * spacing) @ vol.direction.T
        half = 0.5 * np.abs(vol.direction * spacing).sum(axis=1)  # a voxel's half-extent along each world axis
        hit = np.zeros(len(idx), bool)
        for lo, hi in boxes:
            hit |= np.all((centres >= np.asarray(lo) - half) & (centres <= np.asarray(hi) + half), axis=1)
        refine = hit.reshape(labels.shape) if refine is None else refine | hit.reshape(labels.shape)
    try:
        om = octree_hex_mesh(material_of_voxel, labels, spacing, origin, vol.direction, scene.mesh.max_level,
                             refine=refine, min_voxels=scene.mesh.min_subdomain_voxels,
                             small=scene.mesh.small_subdomains)
    except OctreeError as exc:
        raise InputError(scene.path, "mesh.max_level" if "max_level" in str(exc) else "mesh", str(exc)) from None
    sd = om.subdomains
    if sd.merged_voxels:
        log(f"mesh: {sd.merged_voxels} voxels of pieces under {scene.mesh.min_subdomain_voxels} voxels were "
            f"{'merged into their neighbours' if scene.mesh.small_subdomains == 'merge' else 'dropped'}")
    levels = np.bincount(om.mesh.level, minlength=scene.mesh.max_level + 1)
    log(f"mesh: octree of {sd.count} sub-domains, elements per level {levels.tolist()}, "
        f"{om.constraints.count} hanging nodes")
    domains = {"subdomain": om.subdomain, "material": sd.material, "voxels": sd.voxels,
               "adjacency": sd.adjacency, "interface_faces": sd.interface_faces,
               "boundary_elements": om.boundary_elements}
    return om.mesh, om.constraints, domains


# --------------------------------------------------------------------------------------- simulate
def simulate_digest(scene: Scene, model_digest: str) -> str:
    return digest("simulate", model_digest,
                  scene.section_digest("boundary", "loads", "solver", "initial", "blades"),
                  str(scene.output.every))


def resume_digest(scene: Scene, model_digest: str) -> str:
    """What a partial run may be resumed under: the same model, loads, boundary, initial state and time
    axis; the solver's other settings (tolerance, iterations, precision, policy) may change."""
    s = scene.solver
    return digest("resume", model_digest, scene.section_digest("boundary", "loads", "initial"),
                  str(scene.output.every), s.analysis, repr(s.dt), str(s.corotational), s.coupling)


def simulate_stage(scene: Scene, out_dir: Path, force: bool = False, device: str | None = None,
                   progress: bool = True, log: Log = print, resume: bool = False) -> Path:
    import h5py
    from tqdm import tqdm

    from simulate.boundary import SelectionError, resolve
    from simulate.cut_stepper import CutError, CuttingStepper, blade_sweep, replayed
    from simulate.model import read_model
    from simulate.results import ResultsWriter, partial_digest
    from simulate.overlap import whole_body_overlap_note
    from simulate.kernels.pcg import NON_FINITE
    from simulate.simulation import Simulation, pick_device
    from simulate.stress import element_stress, von_mises

    model_path = out_dir / "model.h5"
    target = out_dir / "results.h5"
    partial = out_dir / "results.h5.partial"
    model_digest = stored_digest(model_path)
    if model_digest is None:
        raise InputError(model_path, "model.h5", "missing or incomplete: run `hexcut mesh` first")
    if model_digest != mesh_digest(scene, stored_digest(out_dir / "volume.h5")):
        raise InputError(model_path, "model.h5", "out of date for this scene: run `hexcut mesh` (or `hexcut run`)")
    want = simulate_digest(scene, model_digest)
    if not force and stored_digest(target) == want:
        log(f"simulate: {target} is up to date")
        return target
    model = read_model(model_path)
    try:
        boundary = resolve(model.mesh, scene.boundary, model.lumped_mass())
    except SelectionError as exc:
        raise InputError(scene.path, exc.source, str(exc)) from None
    check_pieces(scene, model, boundary, log)  # a static piece nothing holds is an InputError (pipeline.pieces)
    for note in scene.notes:
        log(f"simulate: note: {note}")
    for sel in boundary.selected:
        log(f"simulate: {sel.source} ({sel.what}): {sel.nodes} nodes" + (f", {sel.faces} faces" if sel.faces else ""))
    settings = scene.solver
    try:
        dev = pick_device(device or settings.device)
    except RuntimeError as exc:
        raise InputError(scene.path, "solver.device" if device is None else "--device", str(exc)) from None
    if settings.coupling == "hybrid":  # said before the set-up, which such an overlap makes long
        note = whole_body_overlap_note(model, settings.overlap_layers)
        if note:
            log(f"simulate: note: {note}")
    sim = Simulation(model, boundary, settings, device=dev)
    run = None  # a cutting run (scene.blades): simulate.cut_stepper.CuttingStepper owns the simulation
    topology = 0  # the index of the run's current topology (results.h5 /topologies)
    if sim.coupling is not None and settings.corotational and settings.coupling_iterations < 20:
        log(f"simulate: note: hybrid coupling under co-rotation with coupling_iterations "
            f"{settings.coupling_iterations}: in the bar and beams benchmarks 1 per step strayed up to 53% "
            "from the monolithic run, 3 up to 15% (benchmarks/RESULTS.md); use 20, or corotational: false "
            "for small strain")
    if sim.coupling is not None and settings.precision == "float32":
        log("simulate: note: hybrid coupling solves in float64 (its interface memory needs exact responses)")
    if any(scene.initial.velocity):
        # prescribed DoFs follow their targets: they start at rest
        sim.set_state(v=np.asarray(scene.initial.velocity)[None, :] * boundary.free_mask)
    started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    every = scene.output.every
    field_dtype = np.float32 if settings.precision == "float32" else np.float64
    resumable = resume_digest(scene, model_digest)
    checkpoint_file = out_dir / "results.checkpoint.h5"
    empty = partial.is_file() and not checkpoint_file.is_file()
    if empty:  # stopped before its first checkpoint: nothing was kept
        log(f"simulate: note: {partial.name} holds no checkpoint (its run stopped before the first); starting over")
        partial.unlink()
    found = partial_digest(partial, checkpoint_file) if partial.is_file() else None
    resuming = resume and found == resumable
    if partial.is_file() and not resuming:
        if force:
            log(f"simulate: --force: discarding the unfinished run in {partial}")
            partial.unlink()
            checkpoint_file.unlink(missing_ok=True)
        elif resume:
            why = "cannot be read" if found is None else "was run with another model, loads, boundary, dt or analysis"
            raise InputError(partial, "results.h5.partial", f"{why}: it cannot be resumed under this scene; "
                             "start over with --force")
        else:
            raise InputError(partial, "results.h5.partial", "an unfinished run is here: continue it with "
                             "--resume, or start over with --force")
    elif resume and not partial.is_file() and not empty:
        log(f"simulate: no {partial.name} to resume; starting from step 0")

    def cut_topology():
        """The checkpoint's view of a cutting run's topology (None while uncut)."""
        return (topology, run.model.mesh.hexes, run.origin) if run is not None and topology else None

    def output(writer, step, t):
        model_now = run.model if run is not None else model
        u = sim.displacement()
        sigma = element_stress(model_now, u, settings.corotational)
        writer.add_output(step, t, u, sim.velocity(), sigma, von_mises(sigma), sim.external_work,
                          sim.solver_guess(),
                          sim.coupling.correction_field() if sim.coupling is not None and step > 0 else None,
                          prescribed_work=sim.prescribed_work, precision_rung=sim.precision_rung,
                          coupling=sim.coupling.memory_state() if sim.coupling is not None else None,
                          topology=cut_topology())

    failed: list = []
    coupling_short: list = []  #: steps whose hybrid coupling stopped above its tolerance
    steps_run = 0
    policy = settings.on_failure
    # the run writes results.h5.partial in place, flushed and checkpointed (sidecar, atomic) at every output
    # step, so whatever ends the process (Ctrl-C, SIGTERM, kill -9, a failed step) leaves it resumable;
    # only the finished file is renamed to results.h5
    if resuming:
        writer = ResultsWriter(partial, model, field_dtype, want, resume=True, checkpoint_path=checkpoint_file)
        ck = writer.checkpoint()
        if ck.topology is not None:  # a cutting run stopped after a cut: its model as the checkpoint has it
            from simulate.cutting import copied_model

            topology, hexes, origin = ck.topology
            chain = writer.topology_chain(topology)
            cut_faces = None
            if chain is not None:  # the run's cuts made again in order: its own patched hierarchy
                sim, cut, replayed_origin, cut_faces = replayed(sim, model, scene.boundary, chain)
                if not (np.array_equal(cut.mesh.hexes, hexes) and np.array_equal(replayed_origin, origin)):
                    raise InputError(partial, "results.h5.partial", "its topologies do not lead to its checkpoint's "
                                     "(a damaged file): start over with --force")
            else:  # written before the parent maps were kept: the cut model built whole
                cut = copied_model(model, hexes, origin)
                sim = Simulation(cut, resolve(cut.mesh, scene.boundary, cut.lumped_mass()), settings, device=dev)
            run = CuttingStepper(cut, scene.boundary, settings, blade_sweep(scene.blades), simulation=sim,
                                 origin=origin, cut_faces=cut_faces)
        sim.restore(ck.step, ck.time, ck.external_work, ck.u, ck.v, ck.guess, ck.prescribed_work,
                    ck.precision_rung)
        if sim.coupling is not None and ck.coupling is not None:
            sim.coupling.restore_memory(ck.coupling)
        log(f"simulate: resuming {partial.name} at step {ck.step}")
    else:
        checkpoint_file.unlink(missing_ok=True)
        writer = ResultsWriter(partial, model, field_dtype, want,
                               overlap=sim.overlap if sim.coupling is not None else None,
                               resume_digest=resumable, checkpoint_path=checkpoint_file)
    if scene.blades and run is None:
        run = CuttingStepper(model, scene.boundary, settings, blade_sweep(scene.blades), simulation=sim)
    try:
        if not resuming:
            output(writer, 0, 0.0)
        bar = tqdm(range(sim.step_index + 1, settings.steps + 1), desc=f"simulate {scene.name}", unit="step",
                   disable=not progress, file=sys.stderr, dynamic_ncols=True, initial=sim.step_index,
                   total=settings.steps)
        for step in bar:
            stop.raise_if_requested()  # a stop whose first raise a library callback swallowed
            try:
                if run is None:
                    stats = sim.step()
                else:
                    cuts = len(run.events)
                    sim = None  # the stepper's Simulation only: one a cut replaces goes with the cut's update
                    try:
                        stats = run.step()
                    finally:
                        sim = run.simulation
                    for event, change in zip(run.events[cuts:], run.changes[cuts:], strict=True):
                        topology = writer.new_topology(
                            run.model, run.origin, event.step, event,
                            sim.overlap.elements if sim.coupling is not None else None, change=change)
            except FloatingPointError as exc:  # the solver met a non-finite state
                raise SimulationFailed(f"simulate: diverged at step {step}: {exc}; try a smaller solver.dt "
                                       f"or more damping") from None
            except CutError as exc:
                _checkpoint(sim, writer, cut_topology())
                raise SimulationFailed(f"simulate: step {step}: {exc}") from None
            writer.add_step(stats)
            steps_run += 1
            if not stats.coupling_reached:
                coupling_short.append(stats)
            if not (np.isfinite(stats.kinetic_energy) and np.isfinite(stats.elastic_energy)) \
                    or stats.failure == NON_FINITE:
                _keep_last_good(sim, writer, cut_topology())
                raise SimulationFailed(f"simulate: diverged at step {step} (t = {stats.time:g} s): "
                                       f"non-finite state; try a smaller solver.dt or more damping")
            if not stats.converged:
                failed.append(stats)
                what = _failure_line(stats, settings)
                if policy == "error":
                    _keep_last_good(sim, writer, cut_topology())
                    raise SimulationFailed(f"{what}; the state before it is kept in results.h5.partial "
                                           "(change the solver settings and continue with --resume; "
                                           "solver.on_failure: warn runs on)")
                if policy == "warn" and len(failed) <= 10:
                    bar.write(f"simulate: warning: {what}", file=sys.stderr)
            bar.set_postfix(cg=stats.cg_iterations, res=f"{stats.residual:.1e}")
            if step % every == 0 or step == settings.steps:
                output(writer, step, stats.time)  # fields and a checkpoint
            elif scene.output.checkpoint_every and step % scene.output.checkpoint_every == 0:
                _checkpoint(sim, writer, cut_topology())
        notes = list(sim.notes)
        for note in notes[:5]:
            log(f"simulate: note: {note}")
        if coupling_short:
            worst = max(coupling_short, key=lambda x: x.coupling_residual)
            log(f"simulate: warning: the hybrid coupling stopped at solver.coupling_iterations "
                f"({settings.coupling_iterations}) above solver.coupling_tolerance ({settings.coupling_tolerance:g}) "
                f"in {len(coupling_short)} of the {steps_run} steps run "
                f"(largest interface residual {worst.coupling_residual:.2e}, step {worst.step}): those steps are "
                "that approximation (results.h5 series/coupling_reached; raise coupling_iterations, or run "
                "coupling: monolithic)")
        if failed:
            log(f"simulate: {'warning: ' if policy == 'warn' else ''}{len(failed)} of {settings.steps} steps did "
                f"not converge (first: {_failure_line(failed[0], settings)}); marked in results.h5 "
                "series/converged and report.json")
        writer.close({
            "scene": scene.text, "scene_path": str(scene.path), "hexcut_version": __version__,
            "git_commit": git_commit(), "device": str(sim.device), "device_name": _device_name(sim.device),
            "precision": settings.precision, "analysis": settings.analysis,
            "corotational": settings.corotational, "dt": settings.dt, "steps": settings.steps,
            "coupling": "hybrid" if sim.coupling is not None else "monolithic",
            "element": getattr(model, "element", "hex8"), "on_failure": policy,
            "failed_steps": len(failed), "notes": "\n".join(notes),
            "boundary_selection": json.dumps([dataclasses.asdict(x) for x in boundary.selected]),
            "started": started, "inputs_digest": want,
            **{k: model.metadata[k] for k in ("index_to_world", "space") if k in model.metadata},
            "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        })
        os.replace(partial, target)
        checkpoint_file.unlink(missing_ok=True)
    except SimulationFailed:
        writer.close_partial()
        raise
    except BaseException:
        writer.close_partial()
        log(f"simulate: stopped; {partial} keeps the last checkpoint (continue with --resume)")
        raise
    with h5py.File(target, "r") as f:
        n_out = f["fields/step"].shape[0] + sum(g["fields/step"].shape[0] for g in f.get("topologies", {}).values())
    log(f"simulate: {settings.steps} steps on {sim.device}, {n_out} output steps -> {target}")
    return target


def _failure_line(stats, settings) -> str:
    """One line: which step failed, why, and with what residual."""
    from simulate.simulation import ENERGY_GROWTH, NONLINEAR_CAP, NONLINEAR_DIVERGED

    why = {
        "iteration_cap": f"PCG stopped at solver.max_iterations ({settings.max_iterations})",
        "breakdown": "PCG broke down (p.Ap <= 0: the operator is not positive definite; a piece nothing holds, "
                     "or a material out of range?)",
        "stagnation": "PCG stagnated (the residual stopped falling, in float64 too: the tolerance may lie below what "
                      "float64 resolves for this system, as at a stiffness contrast of 1e5; raise solver.tolerance)",
        "non_finite": "the solve produced non-finite values",
        NONLINEAR_CAP: f"the co-rotational fixed point did not settle in solver.nonlinear_iterations "
                       f"({settings.nonlinear_iterations}) (try solver.load_step_halving or more steps)",
        NONLINEAR_DIVERGED: "the co-rotational fixed point diverged (its increments kept growing; try "
                            "solver.load_step_halving or more load steps)",
        ENERGY_GROWTH: f"the elastic energy ({stats.elastic_energy:.3g} J) exceeds twice the work done "
                       f"({stats.external_work + stats.prescribed_work:.3g} J): the fixed point ran away",
    }.get(stats.failure, stats.failure)
    return (f"step {stats.step} (t = {stats.time:g} s) did not converge: {why}; relative residual "
            f"{stats.residual:.3g} (solver.tolerance {settings.tolerance:g})")


def _keep_last_good(sim, writer, topology=None) -> None:
    """Put the state before the failed step into the checkpoint, so the partial file resumes from it."""
    sim.rewind()
    _checkpoint(sim, writer, topology)


def _checkpoint(sim, writer, topology=None) -> None:
    """The simulation's state into the writer's checkpoint (and its sidecar); ``topology``: a cutting run's."""
    writer.write_checkpoint(sim.step_index, sim.time, sim.external_work, sim.displacement(), sim.velocity(),
                            sim.solver_guess(), sim.prescribed_work, sim.precision_rung,
                            sim.coupling.memory_state() if sim.coupling is not None else None, topology)


def _device_name(device) -> str:
    try:
        return str(device.name)
    except Exception:
        return str(device)


# ------------------------------------------------------------------------------------------- post
def post_digest(scene: Scene, results_digest: str) -> str:
    # output.format by its value too (the section's text alone would be enough today); "xdmf": a post made
    # before the XDMF sidecars is out of date
    return digest("post", results_digest, scene.section_digest("output"), f"format {scene.output.format}", "xdmf")


def post_stage(scene: Scene, out_dir: Path, force: bool = False, log: Log = print) -> Path:
    from postprocess.report import write_post

    results = out_dir / "results.h5"
    rd = stored_digest(results)
    if rd is None:
        raise InputError(results, "results.h5", "missing or incomplete: run `hexcut simulate` first")
    model_digest = stored_digest(out_dir / "model.h5")
    if model_digest is None or simulate_digest(scene, model_digest) != rd:
        raise InputError(results, "results.h5", "out of date for this scene: run `hexcut simulate` (or `hexcut run`)")
    want = post_digest(scene, rd)
    report = out_dir / "report.json"
    if not force and stored_digest(report) == want:
        log(f"post: {report} is up to date")
        return report
    t0 = time.perf_counter()
    write_post(scene, out_dir / "model.h5", results, out_dir / "post", report, want)
    series = "VTKHDF" if scene.output.format == "vtkhdf" else "VTU/PVD"
    log(f"post: {series}/XDMF/PNG in {out_dir / 'post'}, report {report} ({time.perf_counter() - t0:.1f} s)")
    return report


def run_all(scene: Scene, out_dir: Path, force: bool = False, device: str | None = None, progress: bool = True,
            log: Log = print, resume: bool = False) -> Path:
    preprocess_stage(scene, out_dir, force, log)
    mesh_stage(scene, out_dir, force, log)
    simulate_stage(scene, out_dir, force, device, progress, log, resume=resume)
    return post_stage(scene, out_dir, force, log)
