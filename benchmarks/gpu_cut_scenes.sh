#!/usr/bin/env bash
# GPU machine, one call (issue 14): the steak uncut and cut (Figure 11) through the pipeline's stages on CUDA,
# then per scene the CG iterations, the median step and the cut updates from results.h5 (benchmarks.scene_summary).
# The GPU machine has no vtk, so no post stage. Run after staging Warp (../shared/tools/device-warp/prepare.sh):
#   source /tmp/warp-site/activate.sh && bash benchmarks/gpu_cut_scenes.sh   (SCENES="steak steak_cut"; DEVICE=cpu: a dry run;
#   SCENE_DIR: where the scene files are, workflows/scenes unless given)
set -uo pipefail
export PYTHONPATH="$(pwd)${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
export WARP_CACHE_PATH="${WARP_CACHE_PATH:-/tmp/warp-cache}"
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT/scenes"
for scene in ${SCENES:-steak steak_cut}; do
  dir="$OUT/scenes/$scene"; ok=1
  for stage in preprocess mesh simulate; do
    extra=""; [ "$stage" = simulate ] && extra="--device ${DEVICE:-cuda} --no-progress"
    timeout ${SCENE_LIMIT_S:-150} python3 -m pipeline $stage "${SCENE_DIR:-workflows/scenes}/$scene.yaml" --out "$dir" $extra \
      > "$dir.$stage.log" 2>&1 || { echo "$scene $stage failed: $(tail -1 "$dir.$stage.log")"; ok=0; break; }
  done
  twin="$OUT/scenes/${scene%%_cut*}/results.h5"   # steak_cut...: the steak run before it, its uncut twin
  uncut=""; [ "${scene%%_cut*}" != "$scene" ] && [ -f "$twin" ] && uncut="--uncut $twin"
  [ $ok = 1 ] && python3 -m benchmarks.scene_summary "$dir/results.h5" --label "$scene" --device "${DEVICE:-cuda}" $uncut --out "$OUT/results.jsonl" | tee -a "$OUT/scenes.txt"
done
