"""A CPU run does not print Warp's "could not find the CUDA driver" warning (issue 12).

Warp's native library probes for a CUDA driver at ``wp.init()`` whatever the device, and on a machine without
one writes ``Warp CUDA warning: Could not find or load the NVIDIA CUDA driver ...`` to file descriptor 2;
``simulate.simulation.init_warp`` initialises Warp with fd 2 caught and keeps the warning for a run that
asked for ``cuda``. The CLI runs in a subprocess so that what reaches fd 2 is seen, native output included.
On a machine with a CUDA driver the warning never appears and the first tests pass either way; the last one
then does not apply.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SCENE = """\
name: tiny_cpu
volume: {phantom: block, size: [3, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver: {dt: 0.01, steps: 2, device: DEVICE}
output: {png: false, vtu: false}
"""


def _run(tmp_path: Path, device: str, *extra: str) -> subprocess.CompletedProcess:
    scene = tmp_path / "tiny_cpu.yaml"
    scene.write_text(SCENE.replace("DEVICE", device))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "WARP_CACHE_PATH": str(ROOT / ".warp-cache")}
    return subprocess.run(
        [sys.executable, "-m", "pipeline", "run", str(scene), "--out", str(tmp_path / "out"), "--no-progress", *extra],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        stdin=subprocess.DEVNULL,
    )


def _cuda_driver_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if "CUDA driver" in line]


@pytest.mark.parametrize("device", ["cpu", "auto"])
def test_a_cpu_run_prints_no_cuda_driver_warning(tmp_path, device):
    proc = _run(tmp_path, device)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "out" / "results.h5").is_file()
    assert _cuda_driver_lines(proc.stderr) == [], proc.stderr
    assert _cuda_driver_lines(proc.stdout) == [], proc.stdout
    if device == "auto":
        import warp as wp

        if not wp.is_cuda_available():
            assert "steps on cpu" in proc.stdout, proc.stdout


def test_the_device_override_on_the_command_line_is_quiet_too(tmp_path):
    proc = _run(tmp_path, "cuda", "--device", "cpu")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _cuda_driver_lines(proc.stderr) == [], proc.stderr


def test_asking_for_cuda_without_a_driver_is_one_line_that_says_why(tmp_path):
    from simulate.simulation import init_warp

    import warp as wp

    init_warp()
    if wp.is_cuda_available():
        pytest.skip("this machine has a CUDA device")
    proc = _run(tmp_path, "cuda")
    assert proc.returncode == 2, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    assert lines[0].startswith("hexcut: error: ") and "solver.device" in lines[0], lines
    assert "no CUDA device is available (Warp could not find or load the NVIDIA CUDA driver)" in lines[0], lines
