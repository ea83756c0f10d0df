"""Hostile scene files and paths (tests/hostile/): each one is refused in one line, exit 2, fast and in little memory.

Every corpus file says on its first line what it is and, after ``must fail:``, a piece of the one error line it
must give. An optional second line ``# setup: ...`` names what the test makes in the copied corpus folder
before the run, things git cannot hold (several actions separated by ``;``):

- ``fifo NAME``: a FIFO (``os.mkfifo``); ``symlink NAME TARGET``; ``dir NAME``: a directory;
- ``loop A B``: symlinks A -> B -> A; ``scene-dir`` / ``scene-fifo``: the scene file itself becomes one;
- ``scene-empty``: the scene file is truncated to 0 bytes once its header is read;
- ``file NAME KIND``: a file made by ``FILES[KIND]`` (a volume of a given dtype or rank, an empty file, ...);
- ``unreadable NAME`` / ``unreadable-scene``: chmod 000; as root the CLI then runs without CAP_DAC_OVERRIDE and
  CAP_DAC_READ_SEARCH (``setpriv``), so the permission holds for it too.

A line ``# stage: preprocess`` says the case fails in the preprocess stage (a volume's content): the run folder
may then exist, but must hold nothing. Otherwise the scene loader refuses it and no run folder is made.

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


def _header(path: Path) -> tuple[str, list[list[str]], str]:
    lines = path.read_bytes().decode("utf-8", errors="replace").split("\n")
    first = lines[0]
    assert first.startswith("# ") and "must fail: " in first, f"{path.name}: line 1 must say '# ...; must fail: ...'"
    expect = first.split("must fail: ", 1)[1].strip()
    setup = next((ln[len("# setup: ") :] for ln in lines[1:3] if ln.startswith("# setup: ")), "")
    stage = next((ln[len("# stage: ") :].strip() for ln in lines[1:3] if ln.startswith("# stage: ")), "")
    return expect, [action.split() for action in setup.split(";") if action.strip()], stage


def _h5(make):
    def write(path: Path):
        import h5py

        with h5py.File(path, "w") as f:
            make(f)

    return write


def _npy(make):
    def write(path: Path):
        import numpy as np

        np.save(path, make(np), allow_pickle=True)

    return write


#: what ``file NAME KIND`` writes
FILES = {
    "empty": lambda path: path.write_bytes(b""),
    "csv-ok": lambda path: path.write_text("label,name,E,nu,density\n1,a,1e6,0.3,1000\n"),
    "npy-ones": _npy(lambda np: np.ones((4, 2, 2), np.int32)),
    "npy-object": _npy(lambda np: np.full((4, 2, 2), 1, dtype=object)),
    "npy-complex": _npy(lambda np: np.ones((4, 2, 2), np.complex64)),
    "npy-nan": _npy(lambda np: np.full((4, 2, 2), np.nan)),
    "npy-minus-one": _npy(lambda np: np.full((4, 2, 2), -1, np.int32)),
    "npy-int64-big": _npy(lambda np: np.full((4, 2, 2), 2**40, np.int64)),
    "h5-no-labels": _h5(lambda f: f.create_dataset("data", data=[[[1]]])),
    "h5-labels-group": _h5(lambda f: f.create_group("labels")),
    "h5-rank-1": _h5(lambda f: f.create_dataset("labels", data=[1] * 16)),
    "h5-rank-5": _h5(lambda f: f.create_dataset("labels", data=[[[[[1, 1]] * 2] * 2] * 2] * 2)),
}


def _prepare(folder: Path, scene: Path, setup: list[list[str]]) -> bool:
    """Make what the setup actions name; True when a file was made unreadable."""
    unreadable = False
    for action in setup:
        unreadable |= _prepare_one(folder, scene, action)
    return unreadable


def _prepare_one(folder: Path, scene: Path, action: list[str]) -> bool:
    kind, args = action[0], action[1:]
    if kind in ("unreadable", "unreadable-scene"):
        (folder / args[0] if args else scene).chmod(0)
        return True
    if kind == "scene-empty":
        scene.write_bytes(b"")
    elif kind == "file":
        FILES[args[1]](folder / args[0])
    elif kind == "fifo":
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
    return False


def _without_read_override() -> list[str]:
    """The command prefix under which a chmod 000 file is unreadable to this process's children too."""
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip("running as root without setpriv: a chmod 000 file stays readable")
    return [setpriv, "--bounding-set=-dac_override,-dac_read_search", "--"]


def _limit_memory():
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def test_corpus_is_there():
    assert len(CASES) >= 90, len(CASES)


@pytest.mark.parametrize("case", CASES)
def test_hostile_scene_is_one_line_exit_2(case, tmp_path):
    folder = tmp_path / "hostile"
    shutil.copytree(CORPUS, folder)
    scene = folder / case
    expect, setup, stage = _header(scene)
    prefix = _without_read_override() if _prepare(folder, scene, setup) else []
    env = {**os.environ, "PYTHONPATH": str(ROOT), "WARP_CACHE_PATH": str(ROOT / ".warp-cache")}
    try:
        proc = subprocess.run(
            [
                *prefix,
                sys.executable,
                "-m",
                "pipeline",
                "run",
                str(scene),
                "--out",
                str(tmp_path / "out"),
                "--no-progress",
            ],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=TIMEOUT_S,
            preexec_fn=_limit_memory,
            stdin=subprocess.DEVNULL,
        )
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
    out = tmp_path / "out"
    if stage == "preprocess":  # the run folder is made before the volume is read: it must stay empty
        assert not out.exists() or not any(out.iterdir()), sorted(p.name for p in out.iterdir())
    else:
        assert stage == "", f"{case}: unknown stage {stage!r}"
        assert not out.exists()


# in-process checks of the strict YAML loader and the message helper (fast; the corpus above is end to end)


def test_strict_loader_reads_every_shipped_scene_as_safe_load_does():
    import yaml

    from pipeline.scene import load_yaml

    scenes = sorted((ROOT / "workflows" / "scenes").glob("*.yaml"))
    assert scenes
    for path in scenes:
        text = path.read_text(encoding="utf-8")
        assert load_yaml(path, text) == yaml.safe_load(text), path.name


@pytest.mark.parametrize(
    "text, field, message",
    [
        (
            "boundary:\n  fixed:\n    - {face: xmin}\n    - {face: xmin, face: xmax}\n",
            "boundary.fixed[1].face",
            "duplicate key 'face' at line 4 (columns 8 and 20)",
        ),
        (
            "materials:\n  1: void\n  2: void\n  '1': void\n  1: void\n",
            "materials.1",
            "duplicate key 1 at lines 2 and 5",
        ),
        (
            "solver:\n  rayleigh: {alpha: 1}\n  rayleigh: {beta: 2}\n",
            "solver.rayleigh",
            "duplicate key 'rayleigh' at lines 2 and 3",
        ),
        ("name: !!str &n x\n", "line 1", "anchors and aliases are not allowed (found &n)"),
        ("steps: " + "9" * 4400 + "\n", "steps", "an integer of 4400 characters is too long"),
    ],
)
def test_strict_loader_refuses(text, field, message):
    from pipeline.errors import InputError
    from pipeline.scene import load_yaml

    with pytest.raises(InputError) as info:
        load_yaml(Path("s.yaml"), text)
    assert info.value.field == field and message in info.value.message, str(info.value)


def test_quoted_values_are_cut_to_80_characters():
    from pipeline.scene import short_repr

    assert short_repr("x" * 10_000) == "'" + "x" * 76 + "..." and len(short_repr("x" * 10_000)) == 80
    assert short_repr([1, 2]) == "[1, 2]"
    assert len(short_repr(list(range(10_000)))) == 80


# inputs that look hostile but are fine: they must load to what the plain file gives, not fail

SCENE = """\
name: plain
volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials: MATERIALS
boundary: {fixed: [{face: xmin}]}
solver: {dt: 0.01, steps: 2, device: cpu}
"""


def _meaning(scene):
    return {k: v for k, v in vars(scene).items() if k not in ("text", "raw", "path")}


def test_a_scene_with_a_utf8_bom_loads_as_without_it(tmp_path):
    from pipeline.scene import load_scene

    text = SCENE.replace("MATERIALS", "{1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}}")
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "a" / "s.yaml").write_text(text)
    (tmp_path / "b" / "s.yaml").write_bytes(b"\xef\xbb\xbf" + text.encode())  # Notepad's UTF-8
    assert _meaning(load_scene(tmp_path / "b" / "s.yaml")) == _meaning(load_scene(tmp_path / "a" / "s.yaml"))


def test_a_label_table_with_a_utf8_bom_loads_as_without_it(tmp_path):
    """A spreadsheet's "CSV UTF-8" starts with a BOM: the first column is still ``label``."""
    from pipeline.scene import load_scene

    rows = "label,name,E,nu,density\n1,a,1e6,0.3,1000\n"
    for folder, data in (("a", rows.encode()), ("b", b"\xef\xbb\xbf" + rows.encode())):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "t.csv").write_bytes(data)
        (tmp_path / folder / "s.yaml").write_text(SCENE.replace("MATERIALS", "t.csv"))
    a, b = (load_scene(tmp_path / f / "s.yaml") for f in "ab")
    assert b.materials == a.materials and b.materials[0].E == 1e6 and b.materials[0].label == 1


def test_labels_at_the_ends_of_int32_are_accepted_and_one_beyond_is_not(tmp_path):
    from pipeline.errors import InputError
    from pipeline.scene import load_scene

    mat = "{name: b, E: 1.0e6, nu: 0.3, density: 1000.0}"
    for label, ok in ((2**31 - 1, True), (-(2**31), True), (2**31, False), (-(2**31) - 1, False)):
        path = tmp_path / "s.yaml"
        path.write_text(SCENE.replace("MATERIALS", f"{{1: {mat}, {label}: {mat}}}"))
        if ok:
            assert label in {m.label for m in load_scene(path).materials}
        else:
            with pytest.raises(InputError, match="out of range for a voxel value"):
                load_scene(path)


def test_the_step_guard_follows_the_memory_limit(tmp_path, monkeypatch):
    """solver.steps is refused only over the memory guard (HEXCUT_MAX_VOXELS), which a long run can raise, and
    a small voxel limit (set to keep volumes small) does not lower it."""
    from pipeline.errors import InputError
    from pipeline.scene import STEP_RECORD_BYTES, load_scene
    from preprocess.volume import DEFAULT_MAX_VOXELS

    monkeypatch.delenv("HEXCUT_MAX_VOXELS", raising=False)
    steps = 4 * DEFAULT_MAX_VOXELS // STEP_RECORD_BYTES
    path = tmp_path / "s.yaml"
    text = SCENE.replace("MATERIALS", "{1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}}")
    path.write_text(text.replace("steps: 2", f"steps: {steps}"))
    assert load_scene(path).solver.steps == steps
    path.write_text(text.replace("steps: 2", f"steps: {steps + 1}"))
    with pytest.raises(InputError, match="per-step records"):
        load_scene(path)
    monkeypatch.setenv("HEXCUT_MAX_VOXELS", "100")
    with pytest.raises(InputError, match="per-step records"):
        load_scene(path)
    path.write_text(text)
    assert load_scene(path).solver.steps == 2  # under a voxel limit of 100
    path.write_text(text.replace("steps: 2", f"steps: {steps + 1}"))
    monkeypatch.setenv("HEXCUT_MAX_VOXELS", str(2 * DEFAULT_MAX_VOXELS))
    assert load_scene(path).solver.steps == steps + 1


@pytest.mark.parametrize(
    "key, keys, hint",
    [
        ("matrials", {"materials", "mesh"}, "; did you mean 'materials'?"),
        ("e", {"E", "nu", "density"}, "; did you mean 'E'?"),
        ("tolerence", {"tolerance", "dt"}, "; did you mean 'tolerance'?"),
        ("colour", {"materials", "mesh"}, ""),
        (7, {"materials"}, ""),
    ],
)
def test_unknown_keys_suggest_a_close_one(key, keys, hint):
    from pipeline.scene import _did_you_mean

    assert _did_you_mean(key, keys) == hint


def test_control_characters_in_a_message_are_escaped():
    from pipeline.errors import InputError

    text = str(InputError("/d/vol\nx.npy", "name\r", "got '\x1b[31m'"))
    assert text == "/d/vol\\nx.npy: name\\r: got '\\x1b[31m'" and "\n" not in text
    assert str(InputError("/d/café.npy", "volume.path", "ok")) == "/d/café.npy: volume.path: ok"
