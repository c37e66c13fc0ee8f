#!/usr/bin/env python3
"""A synth scene as a user has it: ``scene.ply`` + COLMAP ``sparse/0`` + ``images/``, no depth, no split.

    gsvisloc synth src --kind room --seed 101 --views 150 --test-views 1
    python3 scripts/user_scene.py src room101

OUT gets ``scene.ply`` and ``images/`` (links to SRC's), ``sparse/0`` (SRC's training model: every view) and,
for the views ``gsvisloc train`` holds out of such a folder (every 8th by sorted name), the hloc files that
``localize`` and ``evaluate`` read: ``queries_with_intrinsics.txt`` and ``gt_test.txt``. No depth maps and no
``synth.json``: training renders its depth, as on a user's scene (the issue's "given as a user has it").
"""
from __future__ import annotations

import argparse
import os
import shutil
from pathlib import Path


def run() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", type=Path, help="A `gsvisloc synth` output folder.")
    p.add_argument("out", type=Path, help="Folder to write (must not exist).")
    a = p.parse_args()
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from stages.data.scenes import load_scene_data
    from stages.geometry.poses import rigid_from_matrix
    from stages.geometry.textio import write_poses, write_queries

    if a.out.exists():
        raise SystemExit(f"{a.out}: exists")
    a.out.mkdir(parents=True)
    os.symlink((a.src / "scene.ply").resolve(), a.out / "scene.ply")
    os.symlink((a.src / "images").resolve(), a.out / "images")
    shutil.copytree(a.src / "sparse" / "0", a.out / "sparse" / "0")
    sd = load_scene_data(a.out)
    write_queries(a.out / "queries_with_intrinsics.txt", {v.name: v.camera for v in sd.test})
    write_poses(a.out / "gt_test.txt", {v.name: rigid_from_matrix(v.cam_from_world) for v in sd.test})
    print(f"{a.out}: {len(sd.train)} training views, {len(sd.test)} held out (every 8th)")


if __name__ == "__main__":
    run()
