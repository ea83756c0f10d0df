"""Hostile scene files and paths (tests/hostile/): each one is refused in one line, exit 2, fast and in little memory.

Every corpus file says on its first line what it is and, after ``must fail:``, a piece of the one error line it
must give. An optional second line ``# setup: ...`` names what the test makes in the copied corpus folder
before the run, things git cannot hold:

- ``fifo NAME``: a FIFO (``os.mkfifo``); ``symlink NAME TARGET``; ``dir NAME``: a directory;
- ``loop A B``: symlinks A -> B -> A; ``scene-dir`` / ``scene-fifo``: the scene file itself becomes one.

Each case runs the real CLI (``python -m pipeline run``) in a subprocess under a 10 s timeout and a 2 GiB
address-space limit: a hang or a memory blow-up fails the case instead of the machine. Add a file to add a case.
"""

from __future__ import annotations

import os
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CORPUS = Path(__file__).resolve().parent / "hostile"
CASES = sorted(p.name for p in CORPUS.glob("*.yaml"))
TIMEOUT_S = 10
MEMORY_LIMIT = 2 << 30  # bytes of address space; the CLI's imports take about a third of it
MAX_LINE = 400  # the error line, temporary path included: a quoted value is cut to 80 characters


def _header(path: Path) -> tuple[str, list[str]]:
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    first = lines[0]
    assert first.startswith("# ") and "must fail: " in first, f"{path.name}: line 1 must say '# ...; must fail: ...'"
    expect = first.split("must fail: ", 1)[1].strip()
    setup = lines[1][len("# setup: "):].split() if len(lines) > 1 and lines[1].startswith("# setup: ") else []
    return expect, setup


def _prepare(folder: Path, scene: Path, setup: list[str]) -> None:
    if not setup:
        return
    kind, args = setup[0], setup[1:]
    if kind == "fifo":
        os.mkfifo(folder / args[0])
    elif kind == "symlink":
        os.symlink(args[1], folder / args[0])
    elif kind == "dir":
        (folder / args[0]).mkdir()
    elif kind == "loop":
        os.symlink(args[1], folder / args[0])
        os.symlink(args[0], folder / args[1])
    elif kind == "scene-dir":
        scene.unlink()
        scene.mkdir()
    elif kind == "scene-fifo":
        scene.unlink()
        os.mkfifo(scene)
    else:
        raise AssertionError(f"{scene.name}: unknown setup {kind!r}")


def _limit_memory():
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def test_corpus_is_there():
    assert len(CASES) >= 13, CASES


@pytest.mark.parametrize("case", CASES)
def test_hostile_scene_is_one_line_exit_2(case, tmp_path):
    folder = tmp_path / "hostile"
    shutil.copytree(CORPUS, folder)
    scene = folder / case
    expect, setup = _header(scene)
    _prepare(folder, scene, setup)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "WARP_CACHE_PATH": str(ROOT / ".warp-cache")}
    try:
        proc = subprocess.run([sys.executable, "-m", "pipeline", "run", str(scene), "--out", str(tmp_path / "out"),
                               "--no-progress"], cwd=ROOT, env=env, capture_output=True, text=True,
                              timeout=TIMEOUT_S, preexec_fn=_limit_memory, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{case}: no answer in {TIMEOUT_S} s (a hang)")
    err = [line for line in proc.stderr.splitlines() if line.strip() and not line.startswith("Warp CUDA warning")]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])
    assert len(err) == 1, err
    line = err[0]
    assert line.startswith("hexcut: error: "), line
    assert expect in line, (expect, line)
    assert len(line) <= MAX_LINE, (len(line), line[:500])
    assert not (tmp_path / "out").exists()


# in-process checks of the strict YAML loader and the message helper (fast; the corpus above is end to end)

def test_strict_loader_reads_every_shipped_scene_as_safe_load_does():
    import yaml

    from pipeline.scene import load_yaml

    scenes = sorted((ROOT / "workflows" / "scenes").glob("*.yaml"))
    assert scenes
    for path in scenes:
        text = path.read_text(encoding="utf-8")
        assert load_yaml(path, text) == yaml.safe_load(text), path.name


@pytest.mark.parametrize("text, field, message", [
    ("boundary:\n  fixed:\n    - {face: xmin}\n    - {face: xmin, face: xmax}\n", "boundary.fixed[1].face",
     "duplicate key 'face' at line 4 (columns 8 and 20)"),
    ("materials:\n  1: void\n  2: void\n  '1': void\n  1: void\n", "materials.1", "duplicate key 1 at lines 2 and 5"),
    ("solver:\n  rayleigh: {alpha: 1}\n  rayleigh: {beta: 2}\n", "solver.rayleigh",
     "duplicate key 'rayleigh' at lines 2 and 3"),
    ("name: !!str &n x\n", "line 1", "anchors and aliases are not allowed (found &n)"),
    ("steps: " + "9" * 4400 + "\n", "steps", "an integer of 4400 characters is too long"),
])
def test_strict_loader_refuses(text, field, message):
    from pipeline.errors import InputError
    from pipeline.scene import load_yaml

    with pytest.raises(InputError) as info:
        load_yaml(Path("s.yaml"), text)
    assert info.value.field == field and message in info.value.message, str(info.value)


def test_quoted_values_are_cut_to_80_characters():
    from pipeline.scene import _short

    assert _short("x" * 10_000) == "'" + "x" * 76 + "..." and len(_short("x" * 10_000)) == 80
    assert _short([1, 2]) == "[1, 2]"
    assert len(_short(list(range(10_000)))) == 80
