"""Pieces of the mesh that nothing holds: refused in a static analysis, noted in a dynamic one.

A segmentation's mesh can fall apart into pieces (specks, a bone fragment, a slab cut off by a crop).
A piece whose prescribed DoFs do not stop its 6 rigid-body motions has no static equilibrium: the
solver would return an arbitrary rigid motion for it (metres of displacement, exit 0). In a dynamic
run it simply moves freely (falls under gravity), which may be intended, so that is a note.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pipeline.errors import InputError

#: pieces named in a dynamic run's note
NAMED = 3

REMEDY = ("hold it (boundary.fixed or boundary.displacement on it) or drop it before meshing: preprocess "
          "`- keep: {largest: N}` keeps the N largest pieces, `- remove_unheld` drops every piece no boundary "
          "entry touches")


def describe_piece(k: int, pieces, materials) -> str:
    """``piece 2 of 3 (label 4 bone, 12 elements, 1.2e-06 m^3, box [..]..[..] m)``."""
    names = {m.label: m.name for m in materials}
    labels = ", ".join(f"{v} {names[v]}" if v in names else str(v) for v in pieces.labels[k])
    lo = ", ".join(f"{v:.4g}" for v in pieces.lo[k])
    hi = ", ".join(f"{v:.4g}" for v in pieces.hi[k])
    which = "label" if len(pieces.labels[k]) == 1 else "labels"
    return (f"piece {k + 1} of {pieces.count} ({which} {labels}; {int(pieces.elements[k])} elements, "
            f"{pieces.volume[k]:.3g} m^3; bounding box [{lo}]..[{hi}] m)")


def check_pieces(scene, model, boundary, log: Callable[[str], None] = print):
    """Find the mesh's pieces and how the resolved ``boundary`` holds each; returns (Pieces, HoldReport)
    (simulate.pieces). Static analysis: a piece not fully held is an InputError (scene file, field
    ``boundary``). Dynamic: one note naming the largest unheld pieces."""
    from simulate.pieces import find_pieces, hold_report

    pieces = find_pieces(model.mesh, model.constraints)
    report = hold_report(pieces, model.mesh, boundary.free_mask)
    n_unheld, n_partly = int(report.unheld.sum()), int(report.partly.sum())
    log(f"simulate: the mesh is {pieces.count} connected piece{'s' if pieces.count > 1 else ''}: "
        f"{int(report.held.sum())} held, {n_partly} partly held, {n_unheld} held by no boundary condition")
    bad = np.flatnonzero(~report.held)
    if scene.solver.analysis == "static":
        if bad.size == 0:
            return pieces, report
        k = int(bad[0])
        r = int(report.rank[k])
        if r == 0:
            what = "is held by no boundary condition (no prescribed DoF on it)"
        else:
            what = (f"is only partly held: its {int(report.prescribed[k])} prescribed DoFs stop {r} of its 6 "
                    f"rigid-body motions (a mechanism)")
        more = f"; {bad.size - 1} more piece{'s are' if bad.size > 2 else ' is'} not held either" \
            if bad.size > 1 else ""
        raise InputError(scene.path, "boundary",
                         f"{describe_piece(k, pieces, model.materials)} {what}, so a static analysis has no "
                         f"unique answer{more}: {REMEDY}")
    unheld = np.flatnonzero(report.unheld)
    if unheld.size:
        named = "; ".join(describe_piece(int(k), pieces, model.materials) for k in unheld[:NAMED])
        rest = f"; and {unheld.size - NAMED} smaller" if unheld.size > NAMED else ""
        log(f"simulate: note: {unheld.size} of {pieces.count} pieces are held by no boundary condition "
            f"(they move freely): {named}{rest}")
    partly = np.flatnonzero(report.partly)
    if partly.size:
        log(f"simulate: note: {partly.size} of {pieces.count} pieces are only partly held (free to rotate or "
            f"slide): {describe_piece(int(partly[0]), pieces, model.materials)}")
    return pieces, report
