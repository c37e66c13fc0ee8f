#!/usr/bin/env bash
# The shipped default model (gsvisloc_cli/weights/default.*), as docs/training.md says: a single-scene model of the
# dev room (synth seed 7, given as scene.ply + sparse/0 + images, every 8th view held out), trained by the
# default recipe from random weights (--init-from none: it cannot start from itself) for MINUTES (default 30),
# packaged under the name `default` with the near-peak read-out: the start of every `gsvisloc train` run
# under the grid layout, i.e. of a room (--init-from auto). Fine-tuning it beat training from scratch on rooms
# it never saw, where the cross-scene model of the first design (scripts/cross_model.sh) did not (EXPERIMENTS.md); no
# cross-scene model of the current design has been trained yet. Not the demo room, so that `gsvisloc demo
# --cross-scene` shows it on a room it never saw. It trains at 320x240, the size of the shipped start, although rooms
# now train at 256x192 by default: a start retrained at 256x192 was level with it as a start on room109 and room303
# (EXPERIMENTS.md, H-R, 2026-12-21), so the shipped one was kept and this script reproduces it.
#   bash scripts/default_model.sh WORK_DIR [MINUTES]
set -euo pipefail
work=${1:?usage: default_model.sh WORK_DIR [MINUTES]}
minutes=${2:-30}
here=$(cd "$(dirname "$0")" && pwd)
rev=$(git -C "$here" rev-parse --short HEAD 2>/dev/null || echo "an unknown commit")
mkdir -p "$work"
[ -d "$work/src_room7" ] || gsvisloc synth "$work/src_room7" --kind room --seed 7 --views 150 --test-views 1 -q
[ -d "$work/room7" ] || python3 "$here/user_scene.py" "$work/src_room7" "$work/room7"
[ -f "$work/room7_run/last.safetensors" ] || gsvisloc train --scenes "$work/room7" -o "$work/room7_run" \
    --minutes "$minutes" --snapshot-minutes 15 --init-from none --image-size 320x240
python3 "$here/package_model.py" "$work/room7_run/last.safetensors" --fine-readout peak \
    --note "default model, a single-scene model of the dev room: bash scripts/default_model.sh WORK $minutes (synth room seed 7, 150 views, every 8th held out; gsvisloc train --scenes WORK/room7 -o WORK/room7_run --minutes $minutes --init-from none --image-size 320x240, the default recipe at 320x240 from random weights; packaged at $rev), the start for fine-tuning on a new scene (train --init-from default); README and EXPERIMENTS.md give its figures"
