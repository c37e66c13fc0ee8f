#!/usr/bin/env bash
# The synthetic scene set of the shipped cross-scene model (docs/training.md, "Several scenes, cross-scene, DDP"); deterministic.
#
#   bash scripts/cross_scenes.sh DIR [JOBS]
#
# DIR/train/   ROOMS rooms (seeds 1000-) + OBJECTS objects (seeds 2000-), VIEWS train views each, GAUSSIANS
#              Gaussians (defaults 140, 60, 12, 60000: many scenes with few views, issue 14): training
# DIR/val/     room 41 + object 51, 40 train + 10 test views: validation during training (cross --test-scenes)
# DIR/unseen/  rooms 61-63 + objects 71-72, 40 train + 20 test views: never used in training or model
#              selection; the published zero-shot figures are measured on their test views.
# Environment: ROOMS, OBJECTS, VIEWS, GAUSSIANS (the training set); VAL_TRAIN, VAL_VIEWS, VAL_GAUSSIANS (val/'s
# train and test views and Gaussians); UNSEEN=0 (no unseen/); GSVISLOC (the command line).
# Scenes already made (their synth.json written) are skipped, so an interrupted run can be rerun.
set -euo pipefail
dir=${1:?usage: cross_scenes.sh DIR [JOBS]}
jobs=${2:-2}
export GSVISLOC=${GSVISLOC:-gsvisloc}  # the command line; "python3 -m gsvisloc_cli" where it is not installed
rooms=${ROOMS:-140}; objects=${OBJECTS:-60}; views=${VIEWS:-12}; gaussians=${GAUSSIANS:-60000}
mkdir -p "$dir/train" "$dir/val" "$dir/unseen"
{
  for i in $(seq 0 $((rooms - 1))); do echo "train/room$((1000 + i)) room $((1000 + i)) $views 1 $gaussians"; done
  for i in $(seq 0 $((objects - 1))); do echo "train/object$((2000 + i)) object $((2000 + i)) $views 1 $gaussians"; done
  echo "val/room41 room 41 ${VAL_TRAIN:-40} ${VAL_VIEWS:-10} ${VAL_GAUSSIANS:-200000}"
  echo "val/object51 object 51 ${VAL_TRAIN:-40} ${VAL_VIEWS:-10} ${VAL_GAUSSIANS:-200000}"
  if [ "${UNSEEN:-1}" = 1 ]; then
    for s in 61 62 63; do echo "unseen/room$s room $s 40 20 200000"; done
    for s in 71 72; do echo "unseen/object$s object $s 40 20 200000"; done
  fi
} | while read -r path rest; do [ -f "$dir/$path/synth.json" ] || echo "$path $rest"; done | xargs -r -P "$jobs" -L 1 sh -c 'OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 $GSVISLOC synth "$0/$1" --kind "$2" --seed "$3" --views "$4" --test-views "$5" --gaussians "$6" -q' "$dir"
echo "scenes in $dir: $(ls -d "$dir"/*/* | wc -l)"
