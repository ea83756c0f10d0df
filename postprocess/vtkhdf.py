"""``post/results.vtkhdf`` (``output.format: vtkhdf``): the whole time series in one VTKHDF file (a transient
UnstructuredGrid), written by VTK's own ``vtkHDFWriter`` with ``WriteAllTimeSteps``.

The writer pulls each time step through the pipeline from :class:`_StepSource`, a temporal source that hands it
the one mesh with that step's arrays. The mesh's points and cells are the same objects at every step, so the
writer stores them once (``Steps/PointOffsets`` all 0) and only the arrays per step. VTK's writer keeps the
step times (``Steps/Values``) in single precision. Read it with VTK 9.3+ / ParaView 5.12+ (``vtkHDFReader``,
VTKHDF 2.x); ParaView 5.11 reads VTKHDF 1.0 only, which has no time steps.
"""

from __future__ import annotations

import errno
from collections.abc import Callable
from pathlib import Path

import numpy as np

#: step index -> (point data, cell data) of that output, name -> array
StepArrays = Callable[[int], tuple[dict, dict]]


def write_vtkhdf(path: Path, nodes: np.ndarray, hexes: np.ndarray, times, step_arrays: StepArrays) -> None:
    """One transient VTKHDF file: hexahedra over ``nodes`` at rest, and per time in ``times`` the arrays
    ``step_arrays(k)`` gives (a (E, 3, 3) tensor as 9 components, as the VTU has it)."""
    import pyvista as pv
    from vtkmodules.vtkCommonCore import vtkObject
    from vtkmodules.vtkIOHDF import vtkHDFWriter

    mesh = pv.UnstructuredGrid({pv.CellType.HEXAHEDRON: np.asarray(hexes, dtype=np.int64)},
                               np.asarray(nodes, dtype=np.float64))
    source = _step_source(mesh, np.asarray(times, dtype=np.float64), step_arrays)
    writer = vtkHDFWriter()
    writer.SetInputConnection(source.GetOutputPort())
    writer.SetFileName(str(path))
    writer.SetWriteAllTimeSteps(True)
    writer.SetCompressionLevel(1)
    # a failure is one line (the CLI's), not VTK's error report; what the system said does not reach us, so
    # EIO stands for it
    shown = vtkObject.GetGlobalWarningDisplay()
    vtkObject.GlobalWarningDisplayOff()
    try:
        written = writer.Write()
    finally:
        vtkObject.SetGlobalWarningDisplay(shown)
    if not written:
        raise OSError(errno.EIO, "vtkHDFWriter could not write the file", str(path))


def _step_source(mesh, times: np.ndarray, step_arrays: StepArrays):
    import vtk
    from vtkmodules.util import numpy_support
    from vtkmodules.util.vtkAlgorithm import VTKPythonAlgorithmBase
    from vtkmodules.vtkCommonExecutionModel import vtkStreamingDemandDrivenPipeline as Pipeline

    def vtk_array(name, value):
        value = np.asarray(value)
        if value.ndim == 3:
            value = value.reshape(len(value), -1)
        a = numpy_support.numpy_to_vtk(np.ascontiguousarray(value), deep=True)
        a.SetName(name)
        return a

    class _StepSource(VTKPythonAlgorithmBase):
        """Temporal source: the time steps in RequestInformation, the asked-for one in RequestData."""

        def __init__(self):
            super().__init__(nInputPorts=0, nOutputPorts=1, outputType="vtkUnstructuredGrid")

        def RequestInformation(self, request, in_info, out_info):  # noqa: N802 (VTK's names)
            info = out_info.GetInformationObject(0)
            info.Set(Pipeline.TIME_STEPS(), [float(t) for t in times], len(times))
            info.Set(Pipeline.TIME_RANGE(), [float(times[0]), float(times[-1])], 2)
            return 1

        def RequestData(self, request, in_info, out_info):  # noqa: N802
            info = out_info.GetInformationObject(0)
            t = info.Get(Pipeline.UPDATE_TIME_STEP()) if info.Has(Pipeline.UPDATE_TIME_STEP()) else times[0]
            k = int(np.argmin(np.abs(times - t)))
            out = vtk.vtkUnstructuredGrid.GetData(out_info)
            out.ShallowCopy(mesh)  # the same points and cells every step: the writer stores them once
            point_data, cell_data = step_arrays(k)
            for name, value in point_data.items():
                out.GetPointData().AddArray(vtk_array(name, value))
            for name, value in cell_data.items():
                out.GetCellData().AddArray(vtk_array(name, value))
            out.GetInformation().Set(vtk.vtkDataObject.DATA_TIME_STEP(), float(times[k]))
            return 1

    return _StepSource()

