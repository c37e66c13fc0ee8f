#!/usr/bin/env bash
# Train the cross-scene model on one GPU in one short call (issue 14): make the scenes there in parallel,
# train in cross mode with bf16 autocast, leave the weights under OUT in pieces small enough to come back.
#
#   bash scripts/train_cross_gpu.sh OUT [MINUTES]        # run from the repository root
#
# OUT       where the model comes back: model.safetensors.part00, .part01, ... (15 MiB pieces; join with
#           `cat OUT/model.safetensors.part* > model.safetensors`), model.json, metrics.jsonl, train.log
# MINUTES   the training budget (default 6: with about 2 minutes of scene making it fits a 9-minute call)
# Environment: WORK (scratch folder, default /tmp/gsvisloc_cross), WHEELS (a folder of wheels for packages the
#   machine lacks: pycolmap, plyfile, blake3; installed with --no-index into WORK/site), ROOMS, OBJECTS, VIEWS,
#   GAUSSIANS (the scene set, scripts/cross_scenes.sh; defaults 240, 100, 16, 60000), BATCH (default 8),
#   DEVICE (default cuda; cpu for the test of the first steps), INIT (default demo_room: the run takes its
#   architecture, the shipped one; `none`: random weights in the preset's architecture, which model settings in
#   EXTRA may change, e.g. --set scene_features=invariant), PRESET (default cpu: the training recipe), EXTRA
#   (more `gsvisloc train` flags, e.g. --set colour_aug=1 --set attn_backend=mixed).
# Nothing here reaches a network: a machine without the packages needs WHEELS (`pip download pycolmap plyfile
# blake3 --no-deps -d wheels` on a machine with the same Python).
set -euo pipefail
out=${1:?usage: train_cross_gpu.sh OUT [MINUTES]}
minutes=${2:-6}
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/.." && pwd)
work=${WORK:-/tmp/gsvisloc_cross}
mkdir -p "$out" "$work"
export PYTHONPATH="$root${PYTHONPATH:+:$PYTHONPATH}"
if ! python3 -c "import pycolmap, plyfile, blake3" 2>/dev/null; then
  wheels=${WHEELS:?"pycolmap, plyfile or blake3 is missing here: set WHEELS to a folder of their wheels"}
  python3 -m pip install -q --no-index --no-deps --target "$work/site" "$wheels"/*.whl
  export PYTHONPATH="$PYTHONPATH:$work/site"
fi
export GSVISLOC="python3 -m gsvisloc_cli"
t0=$(date +%s)
ROOMS=${ROOMS:-240} OBJECTS=${OBJECTS:-100} VIEWS=${VIEWS:-16} GAUSSIANS=${GAUSSIANS:-60000} UNSEEN=0 \
  bash "$here/cross_scenes.sh" "$work/cross" "$(nproc)"
echo "scenes made in $(( $(date +%s) - t0 )) s" | tee "$out/train.log"
args=()
for s in "$work"/cross/train/*; do args+=(--scenes "$s"); done
init=${INIT:-demo_room}
args+=(--init-from "$init")
# shellcheck disable=SC2086
$GSVISLOC train "${args[@]}" --test-scenes "$work/cross/val/room41" --test-scenes "$work/cross/val/object51" \
  --mode cross --preset "${PRESET:-cpu}" -o "$work/run" --minutes "$minutes" --batch-size "${BATCH:-8}" \
  --device "${DEVICE:-cuda}" --set frame_aug=1.0 --set amp=bf16 \
  ${EXTRA:-} 2>&1 | tee -a "$out/train.log"
split -b 15M -d "$work/run/last.safetensors" "$out/model.safetensors.part"
cp "$work/run/last.json" "$out/model.json"
cp "$work/run/metrics.jsonl" "$out/metrics.jsonl"
echo "done in $(( $(date +%s) - t0 )) s: $(ls "$out")" | tee -a "$out/train.log"
