#!/usr/bin/env python3
"""Multi-scene protocol (paper Table 3): one coarse-only model over every scene, tested on each.

    python3 scripts/protocol_multi.py --scenes gs7/chess gs7/fire gs7/heads gs7/office gs7/pumpkin \
        gs7/redkitchen gs7/stairs --out runs/table3 --train-args "--preset paper --epochs 30"

The paper trains it without the fine level: --coarse-only is added unless --train-args has --fine,
--no-fine or --coarse-only.
Resumable: rerun the same command to continue. Writes OUT/multi_scene.{md,json}.
"""
import _protocol_args as A


def run():
    p = A.parser(__doc__)
    A.add_scene_args(p)
    a = p.parse_args()
    from stages.protocols import multi_scene

    scenes = A.scenes_of(a)
    if len(scenes) < 2:
        p.error("the multi-scene protocol needs at least two scenes")
    multi_scene(scenes, a.out, A.split(a.train_args), A.split(a.localize_args))


if __name__ == "__main__":
    A.main(run)
