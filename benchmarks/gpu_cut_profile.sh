#!/usr/bin/env bash
# GPU machine, one call (issues 13 and 14): correctness checks, one blade step's update at 100k and 1M
# elements (cut_update records), and Nsight Compute counters of the fine product and the V-cycle's kernels
# at 1M elements, for the "within 1.5x of the bandwidth floor" target.
# A short budget: SKIP_CHECK=1 SKIP_NCU=1 CUT_SIZES=100 (the 1M-element cut update alone).
# Run after staging Warp and pyamg (../shared/tools/device-warp/prepare.sh 1.19.0 pyamg==5.4.1), as call 2:
#   source .warp-device/b/install.sh && bash benchmarks/gpu_cut_profile.sh        (then PART=2 on the warm machine)
set -uo pipefail
export PYTHONPATH="$(pwd)${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
export WARP_CACHE_PATH=/tmp/warp-cache
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
q() { grep -v "^Module\|^Warp\|^   \|^$"; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/device.txt"
NCU="ncu --clock-control none --section SpeedOfLight --section MemoryWorkloadAnalysis --section LaunchStats --section Occupancy --csv --page details"
if [ "${PART:-1}" = 1 ]; then
[ -z "${SKIP_CHECK:-}" ] && timeout 150 python3 -m benchmarks.gpu_check 2>&1 | q | tail -25 | tee "$OUT/gpu_check.log"
timeout ${CUT_LIMIT_S:-280} python3 -m benchmarks.bench_cut --device cuda --sizes ${CUT_SIZES:-46 100} --faces 100 1000 \
  --steps 2 --out "$OUT/results.jsonl" 2>&1 | q | tee "$OUT/bench_cut.log"
# counters: the fine product (gathered, float32), then every kernel of the first V-cycles (SKIP_NCU=1: none)
[ -z "${SKIP_NCU:-}" ] && timeout 110 $NCU -k regex:'stiffness_apply|stiffness_corners|corner_gather' --launch-count 6 \
  python3 -m benchmarks.profile_multigrid --device cuda --n 100 --out "$OUT/profile.jsonl" > "$OUT/ncu_product.csv" 2> "$OUT/ncu_product.err"
echo "ncu product rc $?"; tail -3 "$OUT/ncu_product.err"
else
timeout 120 $NCU -k regex:'cheb|next|first|transfer|bsr|block_apply|smoothed|residual' --launch-count 60 \
  python3 -m benchmarks.profile_multigrid --device cuda --n 100 --out "$OUT/profile.jsonl" > "$OUT/ncu_cycle.csv" 2> "$OUT/ncu_cycle.err"
echo "ncu cycle rc $?"; tail -3 "$OUT/ncu_cycle.err"
# the MNI152 octree on the GPU (issue 13's real-data target), multigrid and AMG, float64 and float32
OUT="$OUT" LIMIT_S=${REAL_LIMIT_S:-170} RUN_LIMIT_S=40 PRECONDITIONERS="multigrid amg" bash benchmarks/gpu_real_data.sh
fi
grep -h '"Duration"\|"DRAM Throughput"\|"Memory Throughput"\|"Registers Per Thread"\|"Achieved Occupancy"' "$OUT"/ncu_*.csv \
  | awk -F'","' '{print $5" | "$(NF-2)" | "$NF}' | head -80
