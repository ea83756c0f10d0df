"""A real segmentation: MNI152 2009 (ICBM 152 nonlinear symmetric 09a) tissue templates, as shipped inside
the ``nilearn`` package, turned into a grey matter / white matter / CSF label map.

    python -m workflows.mni152 [--out workflows/data/mni152_tissues.nii.gz]

Follows nilearn's own definitions: the brain mask is the T1 template over 0.2 of its maximum
(``nilearn.datasets.load_mni152_brain_mask``); GM and WM are the probability templates; CSF is
mask - GM - WM (clipped at 0); each masked voxel takes the label of its largest probability:
1 grey matter, 2 white matter, 3 CSF, 0 outside. The label map keeps the templates' affine exactly.

nilearn is a workflow-only dependency installed without its own dependencies (its data files are all
this needs, and nilearn is never imported); nibabel, a core dependency, reads and writes the NIfTI.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

import numpy as np

TEMPLATES = {"gm": "mni_icbm152_gm_tal_nlin_sym_09a_converted.nii.gz",
             "wm": "mni_icbm152_wm_tal_nlin_sym_09a_converted.nii.gz",
             "t1": "mni_icbm152_t1_tal_nlin_sym_09a_converted.nii.gz"}
LABELS = {1: "grey matter", 2: "white matter", 3: "CSF"}
BRAIN_MASK_THRESHOLD = 0.2  #: nilearn's load_mni152_brain_mask default
DEFAULT_OUT = Path(__file__).parent / "data" / "mni152_tissues.nii.gz"


def template_dir() -> Path:
    """nilearn's bundled data folder, found without importing nilearn (which needs scikit-learn)."""
    spec = importlib.util.find_spec("nilearn")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("nilearn is not installed: "
                                "`pip install --no-deps -r requirements-workflows.txt`")
    return Path(list(spec.submodule_search_locations)[0]) / "datasets" / "data"


def tissue_labels(gm: np.ndarray, wm: np.ndarray, t1: np.ndarray) -> np.ndarray:
    """(nx, ny, nz) uint8 labels from the three templates (any scale; each is normalised to its maximum)."""
    gm = gm.astype(np.float32) / max(float(gm.max()), 1e-30)
    wm = wm.astype(np.float32) / max(float(wm.max()), 1e-30)
    mask = (t1.astype(np.float32) / max(float(t1.max()), 1e-30)) > BRAIN_MASK_THRESHOLD
    csf = np.clip(mask.astype(np.float32) - gm - wm, 0.0, None)
    labels = (np.argmax(np.stack([gm, wm, csf]), axis=0) + 1).astype(np.uint8)
    labels[~mask] = 0
    return labels


def build(out: Path = DEFAULT_OUT, source: Path | None = None) -> Path:
    import nibabel as nib

    source = source or template_dir()
    images = {k: nib.load(str(source / name)) for k, name in TEMPLATES.items()}
    affine = images["t1"].affine
    for k, img in images.items():
        if not np.allclose(img.affine, affine) or img.shape != images["t1"].shape:
            raise ValueError(f"template {TEMPLATES[k]} is not on the T1 template's grid")
    labels = tissue_labels(*(np.asanyarray(images[k].dataobj) for k in ("gm", "wm", "t1")))
    img = nib.Nifti1Image(labels, affine)
    img.header.set_xyzt_units("mm")
    img.set_sform(affine, code=4)  # MNI152 space
    img.set_qform(affine, code=4)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name("." + out.name + ".tmp.nii.gz")
    nib.save(img, str(tmp))
    tmp.replace(out)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = p.parse_args(argv)
    try:
        path = build(args.out)
    except (FileNotFoundError, ValueError) as exc:
        print(f"mni152: error: {exc}", file=sys.stderr)
        return 2
    import nibabel as nib

    labels = np.asanyarray(nib.load(str(path)).dataobj)
    counts = {LABELS[k]: int((labels == k).sum()) for k in LABELS}
    print(f"mni152: {labels.shape} label map -> {path}; voxels {counts}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
