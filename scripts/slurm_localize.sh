#!/usr/bin/env bash
# Localize a large query list on a SLURM cluster: one array task per shard, then one merge.
#
#   sbatch --array=0-15 scripts/slurm_localize.sh SCENE.ply queries_with_intrinsics.txt IMAGES_DIR MODEL OUT_DIR
#   # when all tasks are done (or with --dependency=afterok:<jobid>):
#   gsvisloc merge OUT_DIR/refined.*-of-16.h5 -o OUT_DIR/refined.h5      # also writes OUT_DIR/refined.txt
#
# Every task shares OUT_DIR: prep-gs and encode-scene are done once by whichever task gets there first and
# reused by the others (the artifacts are written atomically); a task that is killed and resubmitted resumes.
#SBATCH --job-name=gsvisloc
#SBATCH --cpus-per-task=4
#SBATCH --mem=16G
#SBATCH --time=02:00:00
#SBATCH --output=gsvisloc-%A_%a.log
set -euo pipefail
scene=$1 queries=$2 images=$3 model=$4 out=$5
n=${SLURM_ARRAY_TASK_COUNT:?run with sbatch --array=0-(N-1)}
k=${SLURM_ARRAY_TASK_ID:?}
mkdir -p "$out"
gsvisloc localize --scene "$scene" --queries "$queries" --images "$images" --model "$model" \
    -o "$out" --shard "$k/$n" --quiet --json > "$out/summary.$k-of-$n.json"
