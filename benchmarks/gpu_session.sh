#!/usr/bin/env bash
# One call on the GPU machine: device facts, correctness checks, then the step benchmark.
# Run after staging Warp (../shared/tools/device-warp/prepare.sh), as call 2:
#   source .warp-device/b/install.sh && bash benchmarks/gpu_session.sh
# With a copy of an earlier commit in .baseline/ (git archive COMMIT | tar -x -C .baseline), its step
# benchmark runs in the same call on the same card, so the two can be compared (records tagged "baseline").
set -uo pipefail
export PYTHONPATH="$(pwd)${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
export WARP_CACHE_PATH=/tmp/warp-cache
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.mem --format=csv | tee "$OUT/device.txt"
python3 -m benchmarks.gpu_check 2>&1 | tee "$OUT/gpu_check.log"
SIZES="${SIZES:-100 64 32}"
# float32 at the new default (1e-6) and at the old one (1e-4), float64 at 1e-6: speed against error
python3 -m benchmarks.bench_step --device cuda --out "$OUT/results.jsonl" --sizes $SIZES --steps 3 --error-steps 2 2>&1 | tee "$OUT/bench.log"
python3 -m benchmarks.bench_step --device cuda --out "$OUT/results.jsonl" --sizes 100 --steps 3 --error-steps 2 --tolerance 1e-4 2>&1 | tee -a "$OUT/bench.log"
python3 -m benchmarks.bench_step --device cuda --out "$OUT/results.jsonl" --sizes 100 --steps 3 --error-steps 2 --precision float64 --tolerance 1e-6 2>&1 | tee -a "$OUT/bench.log"
if [ -d .baseline/benchmarks ]; then
  echo "baseline: $(cat .baseline/BASELINE 2>/dev/null)" | tee -a "$OUT/bench.log"
  (cd .baseline && PYTHONPATH="$(pwd):${PYTHONPATH#*:}" WARP_CACHE_PATH=/tmp/warp-cache-base python3 -m benchmarks.bench_step --device cuda \
     --out "$OUT/baseline.jsonl" --sizes 100 --steps 3 --error-steps 2) 2>&1 | tee -a "$OUT/bench.log"
fi
python3 -m benchmarks.bench_hard_cases --device cuda --cases ${HARD_CASES:-capped two_material stiff_layer nu cantilever corotational} \
  --out "$OUT/results.jsonl" --md "$OUT/hard_cases.md" 2>&1 | grep -v "^Module" | tail -40 | tee "$OUT/hard_cases.log"
# side by side on the same card: hexcut (Jacobi, multigrid), warp.fem's assembled path (float32, float64);
# scikit-fem + pyamg only where installed (skipped with a message otherwise)
python3 -m benchmarks.bench_side_by_side --device cuda --n ${SBS_SIZES:-32 64 100} \
  --preconditioner ${SBS_PRECONDITIONERS:-jacobi multigrid} --warp-fem-precision float32 float64 \
  --out "$OUT/results.jsonl" 2>&1 | grep -v "^Module" | tee "$OUT/side_by_side.log"
python3 -m benchmarks.bench_side_by_side --plot --out "$OUT/results.jsonl" --png "$OUT/side_by_side.png" || true
