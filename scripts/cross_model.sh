#!/usr/bin/env bash
# The cross-scene model of the first design on CPU (shipped as gsvisloc_cli/weights/default.* until 2026-12-17;
# the default is now scripts/default_model.sh's, which fine-tunes better: EXPERIMENTS.md):
#   bash scripts/cross_model.sh WORK_DIR [MINUTES]
# the scene set of scripts/cross_scenes.sh (many synthetic rooms and objects with few views each), cross mode
# validated on its val/ scenes, started from the demo room's single-scene model (--init-from demo_room), every
# scene moved to a random frame each epoch (frame_aug: rotation and scale, scene and cameras together),
# bounded by MINUTES (default 60; resumable: rerun with a larger value to go on), then packaged. Adam 3e-4,
# LoFTR's fine loss and the window's mean as its read-out: what that model was trained with (the cpu
# recipe's are 1e-3, the heatmap cross-entropy and the near-peak read-out since, measured on single scenes only),
# so that the run resumes and reproduces as it was (a fresh run now starts from the demo room's model of today,
# which has the current design, not the two-pair one of then).
set -euo pipefail
work=${1:?usage: cross_model.sh WORK_DIR [MINUTES]}
minutes=${2:-60}
here=$(cd "$(dirname "$0")" && pwd)
bash "$here/cross_scenes.sh" "$work/cross"
args=()
for s in "$work"/cross/train/*; do args+=(--scenes "$s"); done
resume=()
[ -f "$work/cross_run/last.safetensors" ] && resume=(--resume)
gsvisloc train "${args[@]}" --test-scenes "$work/cross/val/room41" --test-scenes "$work/cross/val/object51" \
    --mode cross -o "$work/cross_run" --minutes "$minutes" --snapshot-minutes 15 --init-from demo_room \
    --lr 3e-4 --set frame_aug=1.0 --set fine_target=l2 --set fine_readout=mean "${resume[@]}"
python3 "$here/package_model.py" "$work/cross_run/last.safetensors" --out "$work/cross_model.safetensors" \
    --note "cross-scene cpu model: bash scripts/cross_model.sh WORK $minutes ($(ls -d "$work"/cross/train/* | wc -l) synth scenes of scripts/cross_scenes.sh, cross mode validated on val/room41 + val/object51, init from the demo room model, frame_aug=1.0, last checkpoint; README and EXPERIMENTS.md give its figures on unseen scenes)"
