#!/usr/bin/env python3
"""Single-scene protocol (paper Tables 1 and 2): a model per scene, tested on that scene's queries.

    gsvisloc dataset 7scenes 7scenes/chess -o gs7/chess --pgt pgt/sfm/7scenes   # then train its 3DGS: gs7/chess/scene.ply
    python3 scripts/protocol_single.py --scenes gs7/* --out runs/table1 --train-args "--preset paper --epochs 30"

Resumable: rerun the same command to continue. Writes OUT/single_scene.{md,json}.
"""
import _protocol_args as A


def run():
    p = A.parser(__doc__)
    A.add_scene_args(p)
    a = p.parse_args()
    from stages.protocols import single_scene

    scenes = A.scenes_of(a)
    if not scenes:
        p.error("give --scenes or --scene-list")
    single_scene(scenes, a.out, A.split(a.train_args), A.split(a.localize_args))


if __name__ == "__main__":
    A.main(run)
