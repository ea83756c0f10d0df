#!/usr/bin/env bash
# GPU machine, one call (issue 14): one blade step's update at 1M elements, this tree against an older one on the
# same machine, alternately (this tree, the base, this tree again), then this tree's profile of one 1,024-face cut
# (pstats kept) and gpu_check. Results: $OUT/results.jsonl (cut_update, cut_profile), bench.log, cut.pstats.
# Stage the base tree here first (the GPU machine has no git history), and Warp (prepare.sh, call 1), then:
#   git archive c941e1a benchmarks simulate | (mkdir -p gpu_base && tar -x -C gpu_base)     # untracked: carried
#   source .warp-device/b/install.sh && HEAD_COMMIT=$(git rev-parse --short HEAD) BASE_COMMIT=c941e1a \
#     BASE_TREE=gpu_base bash benchmarks/gpu_cut_ab.sh
# (set HEAD_COMMIT and BASE_COMMIT on this machine: the device copy has no .git). HEAD2_BEFORE: seconds into the
# call after which the second run of this tree is skipped (default 250). BENCH_ARGS: bench_cut's arguments after
# --device cuda (default: the 1M-element block above; e.g. "--body octree --sizes 64 100 --faces 100 1000 --steps 2"
# for refinements on contact); PROFILE=0 skips the profile; PROFILE_ARGS: profile_cut's arguments after --device cuda
# (default "--n 100 --faces 1000"; e.g. "--body octree --n 64 --faces 1000").
set -uo pipefail
ROOT=$(pwd); OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
BASE_TREE=$(cd "${BASE_TREE:?the base tree, unpacked beside this one}" && pwd)
export PYTHONUNBUFFERED=1 WARP_CACHE_PATH=/tmp/warp-cache
q() { grep -v "^Module\|^Warp\|^   \|^$"; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/device.txt"
bench() { # tree label commit
  (cd "$1" && PYTHONPATH="$1:$PYTHONPATH" HEXCUT_COMMIT=$3 timeout ${CUT_LIMIT_S:-150} python3 -m benchmarks.bench_cut \
    --device cuda ${BENCH_ARGS:---sizes 100 --faces 100 1000 --steps 2} --out "$OUT/results.jsonl" 2>&1 | q | tail -8 \
    | sed "s/^/$2 /" | tee -a "$OUT/bench.log"); }
T0=$(date +%s)
bench "$ROOT" head "$HEAD_COMMIT"; echo "t=$(( $(date +%s)-T0 ))"
bench "$BASE_TREE" base "$BASE_COMMIT"; echo "t=$(( $(date +%s)-T0 ))"
if [ "${PROFILE:-1}" != 0 ]; then
  (PYTHONPATH=$ROOT:$PYTHONPATH HEXCUT_COMMIT=$HEAD_COMMIT timeout 150 python3 -m benchmarks.profile_cut --device cuda \
    ${PROFILE_ARGS:---n 100 --faces 1000} --top 45 --stats "$OUT/cut.pstats" --out "$OUT/results.jsonl" 2>&1 | q > "$OUT/profile_cut.log")
  echo "profile rc $? t=$(( $(date +%s)-T0 ))"
fi
(PYTHONPATH=$ROOT:$PYTHONPATH timeout 60 python3 -m benchmarks.gpu_check 2>&1 | q | tail -25 > "$OUT/gpu_check.log")
echo "check rc $? t=$(( $(date +%s)-T0 ))"
[ $(( $(date +%s)-T0 )) -lt ${HEAD2_BEFORE:-250} ] && bench "$ROOT" head2 "$HEAD_COMMIT"; echo "t=$(( $(date +%s)-T0 ))"
tail -25 "$OUT/gpu_check.log"
