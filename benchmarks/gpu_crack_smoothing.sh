#!/usr/bin/env bash
# GPU machine, one call (issue 14): the steak cut (Figure 11) with the multigrid's fine transfer smoothed around
# the crack (solver.crack_smoothing: RINGS) against not (0), and the uncut steak, in turns (two rounds), through
# the pipeline on CUDA; then gpu_check (CHECK=0 skips it). Results: $OUT/scenes.txt, $OUT/results.jsonl
# (scene_steps records), $OUT/gpu_check.log. After staging Warp (../shared/tools/device-warp/prepare.sh):
#   source .warp-device/b/install.sh && HEXCUT_COMMIT=$(git rev-parse --short HEAD) bash benchmarks/gpu_crack_smoothing.sh
# (RINGS="2", more than one: each in turn; DEVICE=cpu ROUNDS=1 CHECK=0: a dry run on the CPU)
set -uo pipefail
ROOT=$(pwd); OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
SC=$(mktemp -d)
cp workflows/scenes/steak.yaml "$SC/steak.yaml"
names="steak"
for k in 0 ${RINGS:-2}; do
  sed "s/^  precision: float32/  precision: float32\n  crack_smoothing: $k/" workflows/scenes/steak_cut.yaml \
    > "$SC/steak_cut_rings$k.yaml"
  grep -q "crack_smoothing: $k" "$SC/steak_cut_rings$k.yaml" || { echo "no solver.precision line to extend"; exit 1; }
  names="$names steak_cut_rings$k"
done
T0=$(date +%s)
for round in $(seq 1 "${ROUNDS:-2}"); do
  OUT="$OUT/round$round" SCENE_DIR="$SC" SCENES="$names" bash benchmarks/gpu_cut_scenes.sh 2>&1 | grep '^{\|failed'
  sed "s/^/round$round /" "$OUT/round$round/scenes.txt" >> "$OUT/scenes.txt"
  cat "$OUT/round$round/results.jsonl" >> "$OUT/results.jsonl"
  rm -rf "$OUT/round$round"
  echo "round $round t=$(( $(date +%s)-T0 ))"
done
if [ "${CHECK:-1}" != 0 ]; then
  (PYTHONPATH=$ROOT:${PYTHONPATH:-} timeout 240 python3 -m benchmarks.gpu_check 2>&1 | grep "^gpu_check" > "$OUT/gpu_check.log")
  echo "check rc $? t=$(( $(date +%s)-T0 ))"; cat "$OUT/gpu_check.log"
fi
rm -rf "$SC"
