#!/usr/bin/env bash
# GPU machine: multigrid, AMG and Jacobi on the bench_step scene, same card, same call (issue 13).
# Run after staging Warp and pyamg (../shared/tools/device-warp/prepare.sh 1.19.0 pyamg==5.4.1), as call 2:
#   source .warp-device/b/install.sh && bash benchmarks/gpu_multigrid.sh            (PART=1, then PART=2, PART=3)
set -uo pipefail
export PYTHONPATH="$(pwd)${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
export WARP_CACHE_PATH=/tmp/warp-cache
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
q() { grep -v "^Module\|^Warp\|^   \|^$"; }
if [ "${PART:-1}" = 1 ]; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/device.txt"
  timeout 120 python3 -m benchmarks.gpu_check 2>&1 | q | tee "$OUT/gpu_check.log"
  [ -f .warp-device/b/det13.py ] && timeout 60 python3 .warp-device/b/det13.py 2>&1 | q | tee "$OUT/determinism.log"
  timeout 150 python3 -m benchmarks.bench_step --device cuda --out "$OUT/results.jsonl" --sizes 32 64 --steps 5 \
    --error-steps 2 --preconditioner multigrid amg jacobi 2>&1 | q | tee "$OUT/bench.log"
  timeout 200 python3 -m benchmarks.bench_step --device cuda --out "$OUT/results.jsonl" --sizes 100 --steps 5 \
    --error-steps 2 --preconditioner multigrid jacobi 2>&1 | q | tee -a "$OUT/bench.log"
elif [ "${PART}" = 2 ]; then
  timeout 150 python3 -m benchmarks.bench_step --device cuda --out "$OUT/results.jsonl" --sizes 100 --steps 5 \
    --error-steps 2 --tolerance 1e-4 --preconditioner multigrid jacobi 2>&1 | q | tee -a "$OUT/bench.log"
  timeout 120 python3 -m benchmarks.profile_multigrid --device cuda --n 100 --out "$OUT/results.jsonl" 2>&1 | q \
    | tee "$OUT/profile.log"
  timeout 250 python3 -m benchmarks.bench_side_by_side --device cuda --n 100 --solvers ${SBS_SOLVERS:-hexcut warp.fem} --preconditioner multigrid jacobi --warp-fem-precision float32 float64 \
    --out "$OUT/results.jsonl" 2>&1 | q | tee "$OUT/side_by_side.log"
  python3 -m benchmarks.bench_side_by_side --plot --out "$OUT/results.jsonl" --png "$OUT/side_by_side.png" || true
fi
# issue 14: one blade step's update against faces cut and body size (cut_update records); PART=3
if [ "${PART:-1}" = 3 ]; then
  timeout 500 python3 -m benchmarks.bench_cut --device cuda --sizes 46 100 --faces 100 1000 --steps 2 \
    --out "$OUT/results.jsonl" 2>&1 | q | tee "$OUT/bench_cut.log"
fi
