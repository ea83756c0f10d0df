#!/usr/bin/env bash
# GPU machine: the MNI152 octree at contrast 1e6 (issue 13's real-data target) with every preconditioner in
# float64 and float32, and two identical runs compared bit for bit, in one call. The models are built on a
# machine with the preprocessing packages first and carried (the GPU machine has no nibabel/vtk):
#   python -m benchmarks.bench_real_data --mesh-only --spacing-mm 6 3 --models .real-data-models
# then, after staging Warp and pyamg (../shared/tools/device-warp/prepare.sh 1.19.0 pyamg==5.4.1), as call 2
# with carry [.warp-device/b, .real-data-models]:
#   source .warp-device/b/install.sh && pip install --no-deps -q --target /tmp/warp-site \
#     .warp-device/b/wheels/pyamg-*.whl; HEXCUT_COMMIT=<hash> bash benchmarks/gpu_real_data.sh
set -uo pipefail
export PYTHONPATH="$(pwd)${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
export WARP_CACHE_PATH=/tmp/warp-cache
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
MODELS="${MODELS:-.real-data-models}"
q() { grep -v "^Module\|^Warp\|^   \|^$"; }
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/device.txt"
# bit-identical: the 6 mm multigrid float32 run twice (deflation on, the default), displacements compared
for i in 1 2; do
  timeout 120 python3 -m benchmarks.bench_real_data --device ${DEVICE:-cuda} --models "$MODELS" --spacing-mm 6 \
    --preconditioner multigrid --precision float32 --no-warm-up --progress-s 0 --u-dir "$OUT/det$i" \
    --out "$OUT/det.jsonl" 2>&1 | q | tail -3
done
python3 - "$OUT" <<'PY' | tee "$OUT/determinism.log"
import sys, glob, numpy as np
a, b = (np.load(glob.glob(f"{sys.argv[1]}/det{i}/*.npz")[0])["u"] for i in (1, 2))
print("bit-identical" if np.array_equal(a, b) else f"DIFFERENT: max |du| {np.abs(a - b).max():.3e}", a.shape)
PY
for sp in 6 3; do
  timeout ${LIMIT_S:-260} python3 -m benchmarks.bench_real_data --device ${DEVICE:-cuda} --models "$MODELS" --spacing-mm $sp \
    --preconditioner ${PRECONDITIONERS:-multigrid amg jacobi} --precision float64 float32 \
    --run-time-limit-s ${RUN_LIMIT_S:-60} --progress-s 20 --u-dir "$OUT/u" --out "$OUT/results.jsonl" \
    --md "$OUT/real_data_${sp}mm.md" 2>&1 | q | tee -a "$OUT/real_data.log"
done
