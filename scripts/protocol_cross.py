#!/usr/bin/env python3
"""Cross-scene protocol (paper Table 4): train on some scenes, validate on others, test on unseen scenes.

    for s in $(cat scannetpp_all.txt); do gsvisloc dataset scannetpp scannetpp/data/$s -o gspp/$s; done
    # train a 3DGS per scene (gspp/<id>/scene.ply), then, with the paper's split (130 / 7 / 15 scenes):
    python3 scripts/protocol_cross.py --train-list train.txt --val-list val.txt --test-list test.txt \
        --out runs/table4 --train-args "--preset paper --epochs 20"

Coarse-only (--coarse-only) unless --train-args has --fine/--no-fine/--coarse-only. Resumable. Writes OUT/cross_scene.{md,json}.
"""
import _protocol_args as A


def run():
    p = A.parser(__doc__)
    for split in ("train", "val", "test"):
        A.add_scene_args(p, split)
    a = p.parse_args()
    from stages.protocols import cross_scene

    tr, va, te = (A.scenes_of(a, s) for s in ("train", "val", "test"))
    if not tr or not va or not te:
        p.error("give train, val and test scenes (--train/--train-list, ...)")
    cross_scene(tr, va, te, a.out, A.split(a.train_args), A.split(a.localize_args))


if __name__ == "__main__":
    A.main(run)
