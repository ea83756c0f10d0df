"""ParaView's side of hexcut: ``open_run.py`` (a pvpython script) and :func:`view`, which runs it for
``hexcut view RUN --png FILE``."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

from pipeline.errors import InputError

OPEN_RUN = Path(__file__).with_name("open_run.py")
#: an X screen of 24-bit colour: xvfb-run's default (8 bits) has no GLX visual that ParaView can render with
XVFB_SCREEN = "-screen 0 1920x1080x24"


def pvpython_command(script: Path, *args: str) -> list[str]:
    """``pvpython script args``, under ``xvfb-run`` when there is no display and xvfb-run is there. Raises
    InputError (exit 2) when there is no pvpython on the PATH."""
    pvpython = shutil.which("pvpython")
    if pvpython is None:
        raise InputError("pvpython", "PATH", "ParaView's pvpython is not on the PATH: install ParaView (Debian: "
                         "apt-get install paraview python3-paraview xvfb xauth) or add its bin/ to PATH")
    command = [pvpython, str(script), *args]
    if not os.environ.get("DISPLAY") and shutil.which("xvfb-run"):
        # -a takes the first free display from -n on; xvfb-runs started at once from the same number can race for
        # it (a client then meets the other's server: "bad X server connection"), so each process starts elsewhere
        command = ["xvfb-run", "-a", "-n", str(100 + os.getpid() % 800), "-s", XVFB_SCREEN, *command]
    return command


def view(run: Path, png: Path | None = None, step: int | None = None, source: str = "auto") -> int:
    """Show run folder ``run`` in ParaView (open_run.py); returns pvpython's exit code."""
    args = [str(Path(run).resolve())]
    if png is not None:
        args += ["--png", str(Path(png).resolve())]
    if step is not None:
        args += ["--step", str(step)]
    args += ["--source", source]
    return subprocess.run(pvpython_command(OPEN_RUN, *args), check=False).returncode
