#!/usr/bin/env bash
# The shipped object model (gsvisloc_cli/weights/object.*): a single-scene model of the dev object (synth object
# seed 7, an orbit of 150 views given as scene.ply + sparse/0 + images, every 8th held out), trained by the
# default recipe from random weights for MINUTES (default 30). The recipe takes the adaptive point layout there
# by itself, with its 1,024 scene points (half its Gaussians lie in 0.4 % of a uniform grid's cells;
# stages/training/layout.py), so the model is an adaptive-layout one: the start of every new `gsvisloc train` run whose scene takes that layout
# (--init-from auto tries the default room model, then this one). Not obj103, the object of EXPERIMENTS.md's
# figures.
#   bash scripts/object_model.sh WORK_DIR [MINUTES]
set -euo pipefail
work=${1:?usage: object_model.sh WORK_DIR [MINUTES]}
minutes=${2:-30}
here=$(cd "$(dirname "$0")" && pwd)
rev=$(git -C "$here" rev-parse --short HEAD 2>/dev/null || echo "an unknown commit")
mkdir -p "$work"
[ -d "$work/src_obj7" ] || gsvisloc synth "$work/src_obj7" --kind object --seed 7 --views 150 --test-views 1 -q
[ -d "$work/obj7" ] || python3 "$here/user_scene.py" "$work/src_obj7" "$work/obj7"
[ -f "$work/obj7_run/last.safetensors" ] || gsvisloc train --scenes "$work/obj7" -o "$work/obj7_run" \
    --minutes "$minutes" --snapshot-minutes 15 --init-from none
python3 "$here/package_model.py" "$work/obj7_run/last.safetensors" --fine-readout peak \
    --out "$here/../gsvisloc_cli/weights/object.safetensors" \
    --note "object model, a single-scene model of the dev object: bash scripts/object_model.sh WORK $minutes (synth object seed 7, 150 orbit views, every 8th held out; gsvisloc train --scenes WORK/obj7 -o WORK/obj7_run --minutes $minutes --snapshot-minutes 15 --init-from none, the default recipe from random weights, which takes the adaptive layout with 1,024 scene points there; packaged at $rev), the start for fine-tuning on a new object-centric scene (train --init-from auto or object); README and EXPERIMENTS.md give its figures"
