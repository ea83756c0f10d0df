"""pvpython check_outputs.py REQUESTS.json RESULTS.json: open each requested file with the ParaView reader named,
step through every time step and write down what ParaView read (tests/test_paraview.py compares it with
results.h5).

REQUESTS.json: a list of {"file": path, "reader": a paraview.simple reader name}. RESULTS.json: per file, the
reader, ParaView's version, its time steps and per step the numbers of points and cells and, per point and
cell array, [components, tuples, lowest, highest] as VTK's GetRange(-1) has them (the magnitude for more than
one component), or "error" when the reader gave nothing (its messages go to stderr).
"""

from __future__ import annotations

import json
import sys


def read_all(path: str, reader_name: str) -> dict:
    from paraview import servermanager
    from paraview import simple as pv

    # a list for the XDMF readers' file-name properties, a string for the others (as paraview.simple has them)
    prop = {"XDMFReader": "FileNames", "Xdmf3ReaderS": "FileName", "Xdmf3ReaderT": "FileName"}.get(reader_name,
                                                                                                  "FileName")
    value = [path] if reader_name.startswith(("XDMF", "Xdmf3")) else path
    reader = getattr(pv, reader_name)(**{prop: value})
    merged = pv.MergeBlocks(Input=reader)  # a composite (XDMF spatial collection) as one grid
    times = [float(t) for t in reader.TimestepValues] if reader.TimestepValues else []
    steps = []
    for t in times or [None]:
        merged.UpdatePipeline(t) if t is not None else merged.UpdatePipeline()
        data = servermanager.Fetch(merged)
        if data is None or data.GetNumberOfPoints() == 0:
            steps.append({"time": t, "error": "no points"})
            continue

        def arrays(attributes):
            out = {}
            for i in range(attributes.GetNumberOfArrays()):
                a = attributes.GetArray(i)
                if a is None:  # not a numeric array
                    continue
                lo, hi = a.GetRange(-1)
                out[a.GetName()] = [a.GetNumberOfComponents(), a.GetNumberOfTuples(), lo, hi]
            return out

        steps.append({"time": t, "points": data.GetNumberOfPoints(), "cells": data.GetNumberOfCells(),
                      "point_data": arrays(data.GetPointData()), "cell_data": arrays(data.GetCellData())})
    pv.Delete(merged)
    pv.Delete(reader)
    return {"reader": reader_name, "times": times, "steps": steps}


def main() -> int:
    from paraview import servermanager

    requests = json.load(open(sys.argv[1]))
    version = [servermanager.vtkSMProxyManager.GetVersionMajor(), servermanager.vtkSMProxyManager.GetVersionMinor()]
    results = {}
    for r in requests:
        try:
            results[r["file"]] = {"paraview": version, **read_all(r["file"], r["reader"])}
        except Exception as exc:  # one file's failure must not hide what the others show
            results[r["file"]] = {"paraview": version, "reader": r["reader"], "error": f"{type(exc).__name__}: {exc}"}
    with open(sys.argv[2], "w") as f:
        json.dump(results, f, indent=1)
    from paraview import simple

    simple.Disconnect()  # before the interpreter's exit: see postprocess/paraview/open_run.py
    return 0


if __name__ == "__main__":
    sys.exit(main())
