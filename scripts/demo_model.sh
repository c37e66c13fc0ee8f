#!/usr/bin/env bash
# The demo room's single-scene model (gsvisloc_cli/weights/demo_room.*), made as docs/training.md says:
# the demo room (synth seed 0, 100K Gaussians) with 150 mapping views on its training path, given as a user
# has it (scene.ply + sparse/0 + images), trained by the default recipe from random weights (--init-from none,
# as the shipped one was) for 30 minutes. The demo's queries are the 19 mapping views training holds out (every
# 8th by name): never trained on, only its per-epoch validation figure was logged on them (stages/demo.py).
#   bash scripts/demo_model.sh WORK_DIR [MINUTES]
set -euo pipefail
work=${1:?usage: demo_model.sh WORK_DIR [MINUTES]}
minutes=${2:-30}
here=$(cd "$(dirname "$0")" && pwd)
rev=$(git -C "$here" rev-parse --short HEAD 2>/dev/null || echo "an unknown commit")
mkdir -p "$work"
[ -d "$work/demo_src" ] || gsvisloc synth "$work/demo_src" --kind room --seed 0 --gaussians 100000 --views 150 \
    --test-views 10 -q
[ -d "$work/demo_train" ] || python3 "$here/user_scene.py" "$work/demo_src" "$work/demo_train"
gsvisloc train --scenes "$work/demo_train" -o "$work/demo_run" --minutes "$minutes" --snapshot-minutes 10 \
    --init-from none
python3 "$here/package_model.py" "$work/demo_run/last.safetensors" \
    --out "$here/../gsvisloc_cli/weights/demo_room.safetensors" \
    --note "demo room single-scene model: bash scripts/demo_model.sh WORK $minutes (synth room seed 0, 100K Gaussians, 150 mapping views, every 8th held out for validation; gsvisloc train --scenes WORK/demo_train -o WORK/demo_run --minutes $minutes --init-from none (the default recipe of $rev from random weights), last checkpoint; the demo's 10 test views are on another path)"
