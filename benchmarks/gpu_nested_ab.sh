#!/usr/bin/env bash
# GPU machine, one call (issue 14): gpu_check, then the steak uncut and cut (Figure 11) on CUDA with this tree and an
# older one, alternately (this, the base, this, the base), then whether the two trees' steak_cut results.h5 hold the
# same bits but for the timings, then the profile of the steps right after a cut (benchmarks.step_after_cut_profile)
# for this tree. Results: $OUT/scenes.txt and results.jsonl (scene_steps, each run's), $OUT/same_bits.txt,
# $OUT/gpu_check.log (CHECK=0 skips it), $OUT/gc_in_capture.txt (benchmarks.gc_in_capture in both trees; GC_TEST=0
# skips it), $OUT/profile/ (PROFILE=0 skips it). Stage the base tree here first (the GPU machine has no git history):
#   git archive 1d291c4 | (mkdir -p gpu_base && tar -x -C gpu_base)      # untracked: carried with the tree
#   source .warp-device/b/install.sh && HEAD_COMMIT=$(git rev-parse --short HEAD) BASE_COMMIT=1d291c4 \
#     BASE_TREE=gpu_base bash benchmarks/gpu_nested_ab.sh
set -uo pipefail
ROOT=$(pwd); OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
BASE_TREE=$(cd "${BASE_TREE:?the base tree, unpacked beside this one}" && pwd)
export PYTHONUNBUFFERED=1 WARP_CACHE_PATH=/tmp/warp-cache
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/device.txt"
T0=$(date +%s)
if [ "${CHECK:-1}" != 0 ]; then
  (PYTHONPATH=$ROOT:$PYTHONPATH timeout 240 python3 -m benchmarks.gpu_check 2>&1 | grep "^gpu_check" > "$OUT/gpu_check.log")
  echo "check rc $? t=$(( $(date +%s)-T0 ))"; cat "$OUT/gpu_check.log"
fi
if [ "${GC_TEST:-1}" != 0 ]; then  # simulate.captures' suspected cause: a collection inside a capture (CUDA error 901)
  cp "$ROOT/benchmarks/gc_in_capture.py" "$BASE_TREE/benchmarks/"
  for t in "$BASE_TREE:base" "$ROOT:head"; do
    (cd "${t%%:*}" && PYTHONPATH=${t%%:*}:$PYTHONPATH timeout 150 python3 -m benchmarks.gc_in_capture steak_cut \
      "$OUT/gc_${t##*:}" 2>&1 | grep "gc_in_capture\|error" | tail -2 | cut -c1-300 | sed "s/^/${t##*:} /")
    rm -rf "$OUT/gc_${t##*:}"
  done | tee "$OUT/gc_in_capture.txt"
fi
scenes() { # tree label commit
  (cd "$1" && HEXCUT_COMMIT=$3 OUT="$OUT/$2" SCENES="steak steak_cut" bash benchmarks/gpu_cut_scenes.sh 2>&1 | tail -4)
  echo "$2 t=$(( $(date +%s)-T0 ))"; }
for round in 1 2; do
  scenes "$ROOT" "head$round" "$HEAD_COMMIT"
  scenes "$BASE_TREE" "base$round" "$BASE_COMMIT"
done
python3 - "$OUT/head1/scenes/steak_cut/results.h5" "$OUT/base1/scenes/steak_cut/results.h5" <<'EOF' | tee "$OUT/same_bits.txt"
import sys
import h5py
import numpy as np

def datasets(f):
    out = {}
    f.visititems(lambda name, obj: out.__setitem__(name, obj) if isinstance(obj, h5py.Dataset) else None)
    return out

with h5py.File(sys.argv[1]) as a, h5py.File(sys.argv[2]) as b:
    da, db = datasets(a), datasets(b)
    timed = {n for n in da if n == "series/wall_s" or (n.startswith("topology_events/") and n.endswith("_ms"))}
    differ = [n for n in sorted(set(da) & set(db) - timed)
              if not np.array_equal(da[n][()], db[n][()], equal_nan=da[n].dtype.kind in "fc")]
    print(f"steak_cut head vs base: {len(set(da) & set(db) - timed)} datasets compared, {len(differ)} differ "
          f"{differ[:8]}; only in head {sorted(set(da) - set(db))[:5]}, only in base {sorted(set(db) - set(da))[:5]}")
EOF
[ "${PROFILE:-1}" != 0 ] && (PYTHONPATH=$ROOT:$PYTHONPATH timeout 150 python3 -m benchmarks.step_after_cut_profile \
  steak_cut "$OUT/profile" 2>&1 | tail -2)
for run in head1 base1 head2 base2; do sed "s/^/$run /" "$OUT/$run/scenes.txt"; cat "$OUT/$run/results.jsonl" >> "$OUT/results.jsonl"
  done | tee "$OUT/scenes.txt"
rm -rf "$OUT"/head? "$OUT"/base? "$OUT/profile/run"   # the results come back in few files
echo "done t=$(( $(date +%s)-T0 ))"
