#!/usr/bin/env bash
# The synthetic scene set of the shipped cross-scene model (README "The shipped model"); deterministic.
#
#   bash scripts/cross_scenes.sh DIR [JOBS]
#
# DIR/train/   16 rooms (seeds 11-26) + 10 objects (seeds 31-40), 40 train + 10 test views each: training
# DIR/val/     room 41 + object 51: validation during training (cross mode's --test-scenes)
# DIR/unseen/  rooms 61-63 + objects 71-72, 20 test views each: never used in training or model selection;
#              the published figures are measured on their test views.
set -euo pipefail
dir=${1:?usage: cross_scenes.sh DIR [JOBS]}
jobs=${2:-2}
mkdir -p "$dir/train" "$dir/val" "$dir/unseen"
{
  for s in $(seq 11 26); do echo "train/room$s room $s 40 10"; done
  for s in $(seq 31 40); do echo "train/object$s object $s 40 10"; done
  echo "val/room41 room 41 40 10"; echo "val/object51 object 51 40 10"
  for s in 61 62 63; do echo "unseen/room$s room $s 40 20"; done
  for s in 71 72; do echo "unseen/object$s object $s 40 20"; done
} | xargs -P "$jobs" -L 1 sh -c 'OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 gsvisloc synth "$0/$1" --kind "$2" --seed "$3" --views "$4" --test-views "$5" -q' "$dir"
echo "scenes in $dir: $(ls -d "$dir"/*/* | wc -l)"
