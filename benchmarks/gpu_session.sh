#!/usr/bin/env bash
# One call on the GPU machine: device facts, correctness checks, then the step benchmark.
# Run after staging Warp (../shared/tools/device-warp/prepare.sh), as call 2:
#   source .warp-device/b/install.sh && bash benchmarks/gpu_session.sh
set -uo pipefail
export PYTHONPATH="$(pwd)${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
export WARP_CACHE_PATH=/tmp/warp-cache
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.mem --format=csv | tee "$OUT/device.txt"
python3 -m benchmarks.gpu_check 2>&1 | tee "$OUT/gpu_check.log"
python3 -m benchmarks.bench_step --device cuda --out "$OUT/results.jsonl" ${BENCH_ARGS:---sizes 100 8 16 32 64 --steps 3 --error-steps 2 --sweep-n 64} 2>&1 | tee "$OUT/bench.log"
# the EFG overlap's set-up on this host's cores (numba threads), and the hybrid coupling on the GPU
python3 -m benchmarks.bench_overlap --sizes 140 --out "$OUT/results.jsonl" 2>&1 | tee "$OUT/overlap.log"
python3 -m benchmarks.bench_hybrid --device cuda --steps 20 --contrasts 30 --modes "linear k=1" --sweep --out "$OUT/results.jsonl" 2>&1 | grep -v "^Module" | tee "$OUT/hybrid.log"
