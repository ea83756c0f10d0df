"""Every allocation that a file's header or a scene option sizes is checked first (issue 12): run as a hostile
user would, `hexcut` in a subprocess under an address-space limit of 2 GiB (RLIMIT_AS), each case ends
with exit 2 and one line `hexcut: error: FILE: FIELD: ...` that says how much memory it would need, no
traceback, within seconds, without reading the data: a 2-D or 4-D file of 2e9 voxels (a sparse file, or a
header over a small body), FIFOs and devices as volumes, headers that lie about their size,
`mesh.coarsen: 1000`, a label value of 2^31 - 1 under the octree, `close`/`open` radii of 13 and 300,
`resample` to a tiny spacing, compression bombs (gzip/bzip2 NRRD, .nii.gz), phantom sizes. Peak memory
(ru_maxrss of the child) is asserted too."""

import os
import resource
import sys
import time
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest

import volume_files as vf

ROOT = Path(__file__).resolve().parents[1]
LIMIT = 2 << 30  #: RLIMIT_AS of the child: 2 GiB of address space
SECONDS = 30.0  #: "within seconds" on a loaded 2-core machine; each case measured at 1-3 s
MAX_RSS = 512 << 20  #: peak resident memory of the child: the guards read headers, not data
BIG_2D, BIG_4D = (50000, 40000), (1000, 1000, 1000, 2)  #: 2e9 voxels each: 3.7 GiB of int16

SCENE = """\
name: guards
volume: {{path: {path}{spacing}}}
materials:
  1: {{E: 1.0e5, nu: 0.3, density: 1000}}
{more_materials}{preprocess}{mesh}solver: {{dt: 0.01, steps: 1, device: cpu}}
"""


def _limit_memory():  # preexec_fn: the child gets 2 GiB of address space, as a hostile run would
    resource.setrlimit(resource.RLIMIT_AS, (LIMIT, LIMIT))


#: `python -m pipeline ARGS` that writes its own peak RSS (VmHWM, which exec resets) to $HEXCUT_TEST_PEAK at exit:
#: ru_maxrss of a child forked from pytest starts at pytest's own size (hundreds of MiB after test_mni152)
OWN_PEAK = """\
import atexit, os, runpy, sys
def _peak():
    with open("/proc/self/status") as f:
        kib = next(line.split()[1] for line in f if line.startswith("VmHWM:"))
    with open(os.environ["HEXCUT_TEST_PEAK"], "w") as f:
        f.write(kib)
atexit.register(_peak)
sys.argv[0] = "hexcut"
runpy.run_module("pipeline", run_name="__main__", alter_sys=True)
"""


def hexcut(*args, cwd: Path, timeout: float = 60.0, own_peak: bool = False):
    """Run `python -m pipeline ARGS` under the memory limit: (exit code, stderr lines, seconds, peak RSS bytes).
    A child still running after ``timeout`` (a hang) is killed and reported as exit code None. ``own_peak``:
    the child's own peak RSS, without what it inherited from this process at fork (OWN_PEAK)."""
    env = {k: v for k, v in os.environ.items() if k != "HEXCUT_MAX_VOXELS"}
    env.update(PYTHONPATH=str(ROOT), WARP_CACHE_PATH=str(ROOT / ".warp-cache"), OPENBLAS_NUM_THREADS="1",
               OMP_NUM_THREADS="1")
    import subprocess

    err_path = cwd / f"stderr-{time.monotonic_ns()}.txt"
    peak_path = cwd / f"peak-{time.monotonic_ns()}.txt"
    env["HEXCUT_TEST_PEAK"] = str(peak_path)
    launch = ["-c", OWN_PEAK] if own_peak else ["-m", "pipeline"]
    t0 = time.perf_counter()
    with open(err_path, "wb") as err:
        p = subprocess.Popen([sys.executable, *launch, *map(str, args)], cwd=cwd, env=env,
                             stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                             preexec_fn=_limit_memory)
        while True:
            pid, status, usage = os.wait4(p.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() - t0 > timeout:
                p.kill()
                os.wait4(p.pid, 0)
                p.returncode = 0  # reaped here: keep Popen from waiting on it again
                return None, err_path.read_text(errors="replace").splitlines(), time.perf_counter() - t0, 0
            time.sleep(0.02)
    p.returncode = os.waitstatus_to_exitcode(status)
    seconds = time.perf_counter() - t0
    lines = [line for line in err_path.read_text(errors="replace").splitlines() if not line.startswith("Warp")]
    if own_peak:
        return p.returncode, lines, seconds, int(peak_path.read_text()) * 1024
    return p.returncode, lines, seconds, usage.ru_maxrss * 1024


def scene_file(tmp_path: Path, volume: str, preprocess: str = "", mesh: str = "", more_materials: str = "") -> Path:
    spacing = ", spacing: [0.001, 0.001, 0.001]" if volume.endswith((".npy", ".npz", ".h5")) else ""
    text = SCENE.format(path=volume, spacing=spacing, preprocess=preprocess, mesh=mesh,
                        more_materials=more_materials)
    path = tmp_path / "scene.yaml"
    path.write_text(text)
    return path


def refused(tmp_path: Path, scene: Path, stage: str = "preprocess", *needles: str) -> str:
    rc, err, seconds, rss = hexcut(stage, scene, "--out", tmp_path / "out", cwd=tmp_path)
    assert rc == 2, (rc, err)
    assert len(err) == 1 and err[0].startswith("hexcut: error: "), err
    assert "Traceback" not in err[0] and "internal error" not in err[0]
    for needle in needles:
        assert needle in err[0], (needle, err[0])
    assert seconds < SECONDS, seconds
    assert rss < MAX_RSS, rss
    print(f"{seconds:.2f} s, peak RSS {rss / 2**20:.0f} MiB: {err[0]}")
    return err[0]


# ------------------------------------------------------------------------- files of 2e9 voxels, any dims
def _npy_header(shape, dtype=np.int16) -> bytes:
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_2_0(buf, {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)),
                                               "fortran_order": False, "shape": tuple(shape)})
    return buf.getvalue()


def npy_sparse(path: Path, shape) -> Path:
    """An honest .npy of ``shape`` int16 whose data is a hole: 3.7 GiB long, a few KiB on disk."""
    with open(path, "wb") as f:
        f.write(_npy_header(shape))
        f.truncate(f.tell() + int(np.prod(shape, dtype=np.int64)) * 2)
    return path


def npy_header_only(path: Path, shape) -> Path:
    path.write_bytes(_npy_header(shape) + bytes(64))
    return path


def npz_header_only(path: Path, shape) -> Path:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr("labels.npy", _npy_header(shape) + bytes(64))
    return path


def h5_unwritten(path: Path, shape) -> Path:
    """A chunked dataset never written: any read is the fill value, 3.7 GiB of it, from a 2 KiB file."""
    with h5py.File(path, "w") as f:
        f.create_dataset("labels", shape=shape, dtype=np.int16, chunks=tuple(min(n, 100) for n in shape))
    return path


def nifti_header_only(path: Path, shape) -> Path:
    import nibabel as nib

    h = nib.Nifti1Header()
    h.set_data_shape(shape)
    h.set_data_dtype(np.int16)
    h["vox_offset"] = 352
    path.write_bytes(h.binaryblock + bytes(4) + bytes(64))
    return path


def nrrd_header_only(path: Path, shape) -> Path:
    sizes = " ".join(map(str, shape))
    path.write_bytes(f"NRRD0004\ntype: short\ndimension: {len(shape)}\nsizes: {sizes}\nencoding: raw\n"
                     f"endian: little\n\n".encode() + bytes(64))
    return path


def mha_header_only(path: Path, shape) -> Path:
    path.write_bytes(f"ObjectType = Image\nNDims = {len(shape)}\nDimSize = {' '.join(map(str, shape))}\n"
                     "ElementType = MET_SHORT\nElementDataFile = LOCAL\n".encode() + bytes(64))
    return path


BIG_FILES = {
    "2-D .npy, sparse 3.7 GiB": ("vol.npy", npy_sparse, BIG_2D),
    "4-D .npy, sparse 3.7 GiB": ("vol.npy", npy_sparse, BIG_4D),
    "2-D .npy, header only": ("vol.npy", npy_header_only, BIG_2D),
    "2-D .npz member, header only": ("vol.npz", npz_header_only, BIG_2D),
    "4-D .npz member, header only": ("vol.npz", npz_header_only, BIG_4D),
    "2-D .h5, unwritten chunks": ("vol.h5", h5_unwritten, BIG_2D),
    "4-D .h5, unwritten chunks": ("vol.h5", h5_unwritten, BIG_4D),
    "4-D .nii, header only": ("vol.nii", nifti_header_only, BIG_4D),
    "2-D .nrrd, header only": ("vol.nrrd", nrrd_header_only, BIG_2D),
    "2-D .mha, header only": ("vol.mha", mha_header_only, BIG_2D),
}


@pytest.mark.parametrize("case", list(BIG_FILES))
def test_a_file_of_2e9_voxels_of_any_dimensionality_is_refused_from_its_header(case, tmp_path):
    name, write, shape = BIG_FILES[case]
    write(tmp_path / name, shape)
    line = refused(tmp_path, scene_file(tmp_path, name), "preprocess", name, ": labels: ", "2000000000 voxels",
                   "limit", "would need 3.7 GiB to read", "7.5 GiB as int32 labels")
    assert "x".join(map(str, shape)) in line


# ------------------------------------------------------------------------------- paths that are no files
def _fifo(path: Path) -> None:
    os.mkfifo(path)


def _dev_zero(path: Path) -> None:
    path.symlink_to("/dev/zero")


def _directory(path: Path) -> None:
    path.mkdir()


def _loop(path: Path) -> None:
    path.symlink_to(path.name)


DEV_ZERO = "is not a regular file (a character device, through a symlink to /dev/zero)"
NOT_FILES = {  # the scene loader refuses these first (tests/test_hostile_input.py); here each reader does too
    "FIFO named .nrrd": ("vol.nrrd", _fifo, "is not a regular file (a FIFO)"),
    "FIFO named .h5": ("vol.h5", _fifo, "is not a regular file (a FIFO)"),
    "FIFO named .npy": ("vol.npy", _fifo, "is not a regular file (a FIFO)"),
    "FIFO named .nii.gz": ("vol.nii.gz", _fifo, "is not a regular file (a FIFO)"),
    "FIFO named .mha": ("vol.mha", _fifo, "is not a regular file (a FIFO)"),
    "symlink to /dev/zero named .nrrd": ("vol.nrrd", _dev_zero, DEV_ZERO),
    "symlink to /dev/zero named .npz": ("vol.npz", _dev_zero, DEV_ZERO),
    "directory named .nii": ("vol.nii", _directory, "is a directory, not a file"),
    "symlink loop named .vti": ("vol.vti", _loop, "is a symlink loop"),
}

READ_IN_CHILD = """\
import sys
from pipeline.errors import InputError
from preprocess.volume import read_volume, segments_in
for call in (lambda p: segments_in(p), lambda p: read_volume(p, spacing=[1, 1, 1])):
    try:
        call(sys.argv[1])
        print("no error")
    except InputError as exc:
        print(exc)
"""


@pytest.mark.parametrize("case", list(NOT_FILES))
def test_each_reader_refuses_a_path_that_is_not_a_regular_file_before_opening_it(case, tmp_path):
    # read_volume and segments_in themselves, called as the mesh stage and the scene loader call them, in a
    # child under the memory limit and a timeout: a FIFO must not hang them, /dev/zero must not be read
    import subprocess

    name, make, message = NOT_FILES[case]
    make(tmp_path / name)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", READ_IN_CHILD, str(tmp_path / name)], capture_output=True,
                         text=True, timeout=SECONDS, env=env, preexec_fn=_limit_memory, stdin=subprocess.DEVNULL)
    lines = out.stdout.strip().splitlines()
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    segments, read = lines
    assert f"{name}: volume.path: {message}" in read, read
    assert segments == read or segments == "no error" and make is _directory, segments
    print(f"{time.perf_counter() - t0:.2f} s: {read}")


def test_a_detached_nrrd_data_file_that_is_a_fifo_is_refused(tmp_path):
    os.mkfifo(tmp_path / "vol.raw")
    (tmp_path / "vol.nhdr").write_text("NRRD0004\ntype: short\ndimension: 3\nsizes: 6 5 4\nencoding: raw\n"
                                       "endian: little\ndata file: vol.raw\n")
    refused(tmp_path, scene_file(tmp_path, "vol.nhdr"), "preprocess", "vol.raw", ": data file: ",
            "is not a regular file (a FIFO)")


def test_a_metaimage_data_file_that_is_a_fifo_is_refused(tmp_path):
    os.mkfifo(tmp_path / "vol.raw")
    (tmp_path / "vol.mhd").write_text("ObjectType = Image\nNDims = 3\nDimSize = 6 5 4\nElementType = MET_SHORT\n"
                                      "ElementDataFile = vol.raw\n")
    refused(tmp_path, scene_file(tmp_path, "vol.mhd"), "preprocess", "vol.raw", ": ElementDataFile: ",
            "is not a regular file (a FIFO)")


# ------------------------------------------------------------------------------ headers that lie about size
LABELS = np.random.default_rng(0).integers(0, 2, (6, 5, 4)).astype(np.int32)


def _lying_npy(path: Path) -> None:
    path.write_bytes(_npy_header((60, 5, 4), np.int32) + LABELS.tobytes())


def _lying_npz(path: Path) -> None:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr("labels.npy", _npy_header((60, 5, 4), np.int32) + LABELS.tobytes())


def _lying(fmt: str, compress: bool = True):
    def write(path: Path) -> None:
        vf.write_labels(path, LABELS, compress=compress)
        assert vf.lie_about_size(path, LABELS.shape)
    return write


def _truncated_h5(path: Path) -> None:
    vf.write_labels(path, LABELS)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 6 // 10])


LIARS = {  # (file name, writer, what the line must say: expected and actual byte counts)
    ".npy": ("vol.npy", _lying_npy, ("60x5x4 voxels of int32 = 4800 bytes", "holds 480 bytes")),
    ".npz": ("vol.npz", _lying_npz, ("60x5x4 voxels of int32 = 4800 bytes", "holds 480 bytes")),
    ".nii": ("vol.nii", _lying(".nii"), ("60x5x4 voxels of int16 = 2400 bytes", "holds 240 bytes")),
    ".nii.gz": ("vol.nii.gz", _lying(".nii.gz"), ("60x5x4 voxels of int16 = 2400 bytes", "holds 240 bytes")),
    ".nrrd raw": ("vol.nrrd", _lying(".nrrd", False), ("60x5x4 voxels of int16 = 2400 bytes", "holds 240 bytes")),
    ".nrrd gzip": ("vol.nrrd", _lying(".nrrd", True), ("60x5x4 voxels of int16 = 2400 bytes", "holds 240 bytes")),
    ".h5 truncated": ("vol.h5", _truncated_h5, ("its header says", "bytes, the file holds")),
}


@pytest.mark.parametrize("case", list(LIARS))
def test_a_header_that_lies_about_its_size_names_the_expected_and_actual_bytes(case, tmp_path):
    name, write, needles = LIARS[case]
    write(tmp_path / name)
    line = refused(tmp_path, scene_file(tmp_path, name), "preprocess", name, *needles)
    assert "mmap length" not in line


# ------------------------------------------------------------------------- options that size allocations
def _small_volume(tmp_path: Path, top: int = 1) -> str:
    labels = np.zeros((20, 20, 20), np.int32)
    labels[4:16, 4:16, 4:16] = 1
    labels[8:12, 8:12, 8:12] = top
    np.save(tmp_path / "vol.npy", labels)
    return "vol.npy"


@pytest.mark.parametrize("mesh", ["mesh: {coarsen: 1000}\n", "mesh: {coarsen: 1000, max_level: 1}\n",
                                  "mesh: {coarsen: 1000000000}\n"])
def test_a_coarsen_far_beyond_the_volume_is_the_mesh_coarsen_error_without_allocating(mesh, tmp_path):
    # block_majority_labels padded the volume to a multiple of coarsen: 1000^3 int32 = 3.7 GiB
    scene = scene_file(tmp_path, _small_volume(tmp_path), mesh=mesh)
    rc, err, _, _ = hexcut("preprocess", scene, "--out", tmp_path / "out", cwd=tmp_path)
    assert rc == 0, err
    refused(tmp_path, scene, "mesh", "mesh.coarsen", "every voxel is void after coarsening (20, 20, 20) voxels")


def test_a_label_of_2_to_the_31_minus_1_meshes_as_an_octree_without_a_dense_lookup_table(tmp_path):
    # the octree's lookup table was sized by the label values: 2^31 int32 = 8 GiB
    scene = scene_file(tmp_path, _small_volume(tmp_path, 2**31 - 1), mesh="mesh: {max_level: 1}\n",
                       more_materials="  2147483647: {E: 2.0e5, nu: 0.3, density: 1000}\n")
    for stage in ("preprocess", "mesh"):
        rc, err, seconds, rss = hexcut(stage, scene, "--out", tmp_path / "out", cwd=tmp_path)
        assert rc == 0, err
        assert seconds < SECONDS and rss < MAX_RSS, (seconds, rss)
    print(f"mesh: {seconds:.2f} s, peak RSS {rss / 2**20:.0f} MiB")
    with h5py.File(tmp_path / "out" / "model.h5") as f:
        label, material = f["mesh/label"][()], f["mesh/material"][()]
    assert set(label.tolist()) == {1, 2**31 - 1}
    assert np.all(material[label == 1] == 0) and np.all(material[label == 2**31 - 1] == 1)


@pytest.mark.parametrize("op, radius, need", [("close", 300, "PiB"), ("open", 300, "PiB"),
                                              ("close", 13, "1.5 GiB"), ("open", 13, "1.5 GiB")])
def test_a_morphology_radius_over_the_memory_limit_is_refused_first(op, radius, need, tmp_path):
    # radius 300: the ball alone (601^3 int64 temporaries) ended in a MemoryError; radius 13: scipy's offset
    # table of 8 B x ball voxels x 27^3 border positions takes 1.5 GiB
    scene = scene_file(tmp_path, _small_volume(tmp_path), preprocess=f"preprocess:\n  - {op}: {{radius: {radius}}}\n")
    refused(tmp_path, scene, "preprocess", f"preprocess[0].{op}.radius", f"radius {radius}", "would need about",
            need, "over the memory limit of 1.0 GiB")


@pytest.mark.parametrize("spacing, voxels", [("1.0e-300", "1e+90"), ("1.0e-7", "8e+15")])
def test_a_resample_to_a_tiny_spacing_is_refused_before_its_index_arrays(spacing, voxels, tmp_path):
    scene = scene_file(tmp_path, _small_volume(tmp_path),
                       preprocess=f"preprocess:\n  - resample: {{spacing: {spacing}}}\n")
    refused(tmp_path, scene, "preprocess", "preprocess[0].resample", f"{voxels} voxels", "over the limit",
            "would need", "as int32 labels")


def test_the_memory_limit_itself_lets_a_normal_run_through(tmp_path):
    # the control: preprocess (close radius 2, resample) and mesh (coarsen 2) under the same 2 GiB limit
    scene = scene_file(tmp_path, _small_volume(tmp_path),
                       preprocess="preprocess:\n  - close: {radius: 2}\n  - resample: {spacing: 0.0005}\n",
                       mesh="mesh: {coarsen: 2}\n")
    for stage in ("preprocess", "mesh"):
        rc, err, seconds, rss = hexcut(stage, scene, "--out", tmp_path / "out", cwd=tmp_path)
        assert rc == 0, err
    assert (tmp_path / "out" / "model.h5").is_file()


# ------------------------------------------------------------------------------------- compression bombs
BOMB_BYTES = 200_000_000  #: what the bomb decompresses to: 200 MB of zeros from a ~200 KB file
BOMB_RSS = 200 << 20  #: the refusal stays near the CLI's own 70-100 MiB; decompressing it took 413 MiB


def _deflate(*parts: bytes, zeros: int = 0) -> bytes:
    """One gzip member of ``parts`` followed by ``zeros`` zero bytes, compressed a MiB at a time."""
    import zlib

    c = zlib.compressobj(9, zlib.DEFLATED, zlib.MAX_WBITS | 16)
    out = [c.compress(b"".join(parts))]
    block = bytes(1 << 20)
    for start in range(0, zeros, len(block)):
        out.append(c.compress(block[: min(len(block), zeros - start)]))
    return b"".join(out) + c.flush()


def _nrrd_head(sizes, encoding: str) -> bytes:
    return (f"NRRD0004\ntype: short\ndimension: 3\nsizes: {' '.join(map(str, sizes))}\nencoding: {encoding}\n"
            "endian: little\nspace units: \"mm\" \"mm\" \"mm\"\n\n").encode()


def _nifti_head(shape) -> bytes:
    import nibabel as nib

    h = nib.Nifti1Header()
    h.set_data_shape(shape)
    h.set_data_dtype(np.int16)
    h.set_xyzt_units("mm")
    h["vox_offset"] = 352
    return h.binaryblock + bytes(4)


def nrrd_gzip_bomb(path: Path) -> None:
    path.write_bytes(_nrrd_head((8, 8, 8), "gzip") + _deflate(zeros=BOMB_BYTES))


def nrrd_bzip2_bomb(path: Path) -> None:
    import bz2

    c = bz2.BZ2Compressor(9)
    block = bytes(1 << 20)
    body = b"".join(c.compress(block) for _ in range(BOMB_BYTES // len(block))) + c.flush()
    path.write_bytes(_nrrd_head((8, 8, 8), "bzip2") + body)


def nifti_gzip_bomb(path: Path) -> None:
    # the 8^3 voxels nibabel would read are an honest block of label 1: before, the 200 MB after them were
    # never looked at and the file read as a valid volume
    path.write_bytes(_deflate(_nifti_head((8, 8, 8)), np.ones(512, "<i2").tobytes(), zeros=BOMB_BYTES))


def nrrd_gzip_huge_header(path: Path) -> None:
    path.write_bytes(_nrrd_head((10000, 10000, 10000), "gzip") + _deflate(zeros=1 << 20))


def nifti_gzip_huge_header(path: Path) -> None:
    path.write_bytes(_deflate(_nifti_head((10000, 10000, 10000)), zeros=1 << 20))


BOMBS = {  # (file name, writer, what the line must say)
    "gzip .nrrd, 8^3 claimed, 200 MB": ("vol.nrrd", nrrd_gzip_bomb, (
        "8x8x8 voxels of int16 = 1024 bytes of data, but its gzip data decompresses to more than 1024 bytes",
        "decompression stopped there (a compression bomb")),
    "bzip2 .nrrd, 8^3 claimed, 200 MB": ("vol.nrrd", nrrd_bzip2_bomb, (
        "8x8x8 voxels of int16 = 1024 bytes of data, but its bzip2 data decompresses to more than 1024 bytes",
        "a compression bomb")),
    ".nii.gz, 8^3 claimed, 200 MB": ("vol.nii.gz", nifti_gzip_bomb, (
        "8x8x8 voxels of int16 = 1024 bytes of data, but its gzip data decompresses to more than 66912 bytes "
        "(352 before the data + 1024 of data + 65536 to spare)", "a compression bomb")),
    "gzip .nrrd claiming 10^12 voxels": ("vol.nrrd", nrrd_gzip_huge_header, (
        ": labels: 10000x10000x10000 = 1000000000000 voxels exceed the limit", "would need 1.8 TiB to read")),
    ".nii.gz claiming 10^12 voxels": ("vol.nii.gz", nifti_gzip_huge_header, (
        ": labels: 10000x10000x10000 = 1000000000000 voxels exceed the limit", "would need 1.8 TiB to read")),
}


@pytest.mark.parametrize("case", list(BOMBS))
def test_a_compression_bomb_is_refused_before_it_is_decompressed(case, tmp_path):
    # pynrrd decompresses the whole payload before it compares sizes (a bomb of any size fills memory first);
    # nibabel reads only what the header says (the rest passed unseen). Now the header's byte count bounds the
    # decompression, checked against the memory limit first
    name, write, needles = BOMBS[case]
    write(tmp_path / name)
    assert (tmp_path / name).stat().st_size < 2 << 20  # a small file
    rc, err, seconds, rss = hexcut("preprocess", scene_file(tmp_path, name), "--out", tmp_path / "out", cwd=tmp_path,
                                   own_peak=True)
    assert rc == 2 and len(err) == 1 and err[0].startswith(f"hexcut: error: {tmp_path / name}: "), (rc, err)
    for needle in needles:
        assert needle in err[0], (needle, err[0])
    assert seconds < SECONDS and rss < BOMB_RSS, (seconds, rss / 2**20)
    print(f"{seconds:.2f} s, peak RSS {rss / 2**20:.0f} MiB: {err[0]}")


def test_an_honest_compressed_volume_still_reads_and_decompresses_once_bounded(tmp_path):
    # the control: gzip and bzip2 NRRD and .nii.gz of the right size read as before, through the CLI
    import nrrd

    labels = np.zeros((30, 20, 10), np.int16)
    labels[2:28, 2:18, 2:8] = 1
    for name, write in (("g.nrrd", lambda p: nrrd.write(str(p), labels, {"encoding": "gzip"}, index_order="F")),
                        ("b.nrrd", lambda p: nrrd.write(str(p), labels, {"encoding": "bzip2"}, index_order="F")),
                        ("n.nii.gz", lambda p: vf.write_labels(p, labels))):
        write(tmp_path / name)
        rc, err, _, _ = hexcut("preprocess", scene_file(tmp_path, name), "--out", tmp_path / name.split(".")[0],
                               cwd=tmp_path)
        assert rc == 0, (name, err)
        from preprocess.volume import read_volume

        assert np.array_equal(read_volume(tmp_path / name.split(".")[0] / "volume.h5").labels, labels), name


# ------------------------------------------------------------------------------- phantoms sized by the scene
PHANTOM_SCENE = """\
volume: {{phantom: {name}, size: {size}, spacing: [0.001, 0.001, 0.001]}}
materials:
  1: {{E: 1.0e5, nu: 0.3, density: 1000}}
  2: {{E: 1.0e5, nu: 0.3, density: 1000}}
  3: {{E: 1.0e5, nu: 0.3, density: 1000}}
solver: {{dt: 0.01, steps: 1, device: cpu}}
"""


@pytest.mark.parametrize("name, size, needles", [
    ("block", [100000, 100000, 100000], ("a block phantom of 100000x100000x100000 = 1e+15 voxels would need "
                                         "3.6 PiB to build, over the memory limit of 1.0 GiB (4 bytes x "
                                         "HEXCUT_MAX_VOXELS = 268435456)",)),
    ("steak", [20000, 20000, 1], ("a steak phantom of 20000x20000x1 = 4e+08 voxels would need 16.4 GiB",)),
    # under the voxel limit, but the steak's float64 outline grids of 6000 x 6000 would take 1.3 GiB
    ("steak", [6000, 6000, 1], ("a steak phantom of 6000x6000x1 = 3.6e+07 voxels would need 1.5 GiB",)),
    # beyond a float (before: exit 3, "ValueError: Maximum allowed dimension exceeded")
    ("block", [10**400, 1, 1], ("= over 1e+299 voxels would need over 1e+300 bytes to build",)),
], ids=["block-100000^3", "steak-20000x20000x1", "steak-6000x6000x1", "block-10^400"])
def test_a_phantom_size_over_the_memory_limit_is_refused_before_any_voxel_is_allocated(name, size, needles,
                                                                                       tmp_path):
    # before: exit 3, "internal error: MemoryError: Unable to allocate 3.55 PiB for an array with shape
    # (100000, 100000, 100000)"; a size that fits the address space would have been allocated and filled
    scene = tmp_path / "scene.yaml"
    scene.write_text(PHANTOM_SCENE.format(name=name, size=size))
    refused(tmp_path, scene, "preprocess", f"{scene}: volume.size: ", *needles, "use a smaller size or raise "
            "HEXCUT_MAX_VOXELS")
