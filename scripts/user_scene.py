#!/usr/bin/env python3
"""A synth scene as a user has it: COLMAP (default), an INRIA 3DGS training output, or a nerfstudio splatfacto run.

    gsvisloc synth src --kind room --seed 101 --views 150 --test-views 1
    python3 scripts/user_scene.py src room101                       # scene.ply + sparse/0 + images/
    python3 scripts/user_scene.py src inria_out --layout inria      # + inria_out_source/ (images/, sparse/0)
    python3 scripts/user_scene.py src ns --layout splatfacto        # ns/data, ns/run, ns/export/splat.ply

``colmap``: OUT gets ``scene.ply`` and ``images/`` (links to SRC's), ``sparse/0`` (SRC's training model: every
view) and, for the views ``gsvisloc train`` holds out of such a folder (every 8th by sorted name), the hloc files
that ``localize`` and ``evaluate`` read: ``queries_with_intrinsics.txt`` and ``gt_test.txt``; SRC's test views (its
other path, ``synth --test-views N``) become ``queries_other_path.txt`` and ``gt_other_path.txt``, kept out of
``sparse/0``. No depth maps and no ``synth.json``: training renders its depth, as on a user's scene.

``inria``: what graphdeco-inria's ``train.py -s OUT_source -m OUT --eval`` leaves: ``OUT/point_cloud/
iteration_{7000,30000}/point_cloud.ply`` (both SRC's scene.ply), ``OUT/cameras.json`` written as its
``camera_to_JSON`` does (test cameras first, ``img_name`` without extension, camera-to-world rotation rows, centre,
focal lengths through the field of view), ``OUT/cfg_args`` (``str(Namespace(...))``) and the source folder
``OUT_source/`` with flat image names (``train_000.png``) and a COLMAP text model ``sparse/0``
(``--no-sparse`` leaves it out, so that cameras.json is all there is).

``splatfacto``: SRC's scene taken as a PLY exported by ``ns-export gaussian-splat`` (``ns/export/splat.ply``), so
in nerfstudio's dataparser frame; ``ns/run/dataparser_transforms.json`` holds a fixed rotation, translation and
scale (``--seed``), and ``ns/data/transforms.json`` the cameras in the frame before that transform (OpenGL
camera-to-world, as nerfstudio's data). Every layout writes ``OUT/truth.txt``: the hloc poses (cam_from_world) an
adapter must recover, in the PLY's frame, under the names it will give the views.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _views(src: Path):
    from stages.data.scenes import load_scene_data

    sd = load_scene_data(src)
    return sorted(sd.train + sd.test, key=lambda v: v.name)


def colmap_layout(src: Path, out: Path) -> None:
    from stages.data.scenes import load_scene_data
    from stages.geometry.poses import rigid_from_matrix
    from stages.geometry.textio import write_poses, write_queries

    out.mkdir(parents=True)
    os.symlink((src / "scene.ply").resolve(), out / "scene.ply")
    os.symlink((src / "images").resolve(), out / "images")
    shutil.copytree(src / "sparse" / "0", out / "sparse" / "0")
    sd = load_scene_data(out)
    write_queries(out / "queries_with_intrinsics.txt", {v.name: v.camera for v in sd.test})
    write_poses(out / "gt_test.txt", {v.name: rigid_from_matrix(v.cam_from_world) for v in sd.test})
    write_poses(out / "truth.txt", {v.name: rigid_from_matrix(v.cam_from_world) for v in sd.train + sd.test})
    other = load_scene_data(src).test  # the synth scene's test path
    write_queries(out / "queries_other_path.txt", {v.name: v.camera for v in other})
    write_poses(out / "gt_other_path.txt", {v.name: rigid_from_matrix(v.cam_from_world) for v in other})
    print(f"{out}: {len(sd.train)} training views, {len(sd.test)} held out (every 8th), {len(other)} on another path")


def _flat(name: str) -> str:
    return name.replace("/", "_")


def inria_layout(src: Path, out: Path, sparse: bool = True) -> None:
    from stages.geometry.poses import rigid_from_matrix
    from stages.geometry.textio import write_poses

    views = _views(src)
    source = out.parent / f"{out.name}_source"
    (source / "images").mkdir(parents=True)
    for v in views:
        os.symlink(v.image_path.resolve(), source / "images" / _flat(v.name))
    if sparse:
        import pycolmap

        rec = pycolmap.Reconstruction()
        cam = v.camera
        cam.camera_id = 1
        rec.add_camera_with_trivial_rig(cam)
        for i, v in enumerate(views, start=1):
            rec.add_image_with_trivial_frame(pycolmap.Image(name=_flat(v.name), camera_id=1, image_id=i),
                                             rigid_from_matrix(v.cam_from_world))
        (source / "sparse" / "0").mkdir(parents=True)
        rec.write_text(str(source / "sparse" / "0"))
    for it in (7000, 30000):
        d = out / "point_cloud" / f"iteration_{it}"
        d.mkdir(parents=True)
        os.symlink((src / "scene.ply").resolve(), d / "point_cloud.ply")
    # INRIA's camera_to_JSON: W2C = inverse of [R^T | T] is camera-to-world; fx = fov2focal(focal2fov(f, w), w)
    held = {v.name for i, v in enumerate(views) if i % 8 == 0}  # --eval: its llffhold = 8 on sorted names
    order = [v for v in views if v.name in held] + [v for v in views if v.name not in held]
    cams = []
    for i, v in enumerate(order):
        c2w = np.linalg.inv(np.vstack([v.cam_from_world, [0, 0, 0, 1]]))
        fx, fy = (float(p) for p in v.camera.params[:2])
        fov = lambda f, n: 2 * np.arctan(n / (2 * f))  # noqa: E731
        focal = lambda a, n: n / (2 * np.tan(a / 2))  # noqa: E731
        cams.append({"id": i, "img_name": Path(_flat(v.name)).stem, "width": v.camera.width,
                     "height": v.camera.height, "position": c2w[:3, 3].tolist(),
                     "rotation": [row.tolist() for row in c2w[:3, :3]],
                     "fy": focal(fov(fy, v.camera.height), v.camera.height),
                     "fx": focal(fov(fx, v.camera.width), v.camera.width)})
    (out / "cameras.json").write_text(json.dumps(cams))
    (out / "cfg_args").write_text(f"Namespace(data_device='cuda', eval=True, images='images', model_path="
                                  f"{str(out)!r}, resolution=-1, sh_degree=3, source_path={str(source.resolve())!r}, "
                                  f"white_background=False)")
    write_poses(out / "truth.txt", {_flat(v.name): rigid_from_matrix(v.cam_from_world) for v in views})
    print(f"{out}: INRIA output of {len(views)} views ({source} with{'' if sparse else 'out'} sparse/0)")


def splatfacto_layout(src: Path, out: Path, seed: int = 0) -> None:
    from stages.datasets.splatfacto import from_dataparser_frame
    from stages.geometry.nerfstudio import write_transforms
    from stages.geometry.poses import rigid_from_matrix, rotmat_from_wxyz
    from stages.geometry.textio import write_poses

    views = _views(src)
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    T = np.concatenate([rotmat_from_wxyz(q / np.linalg.norm(q)), rng.normal(size=(3, 1))], 1)
    s = float(rng.uniform(0.2, 0.5))
    (out / "data" / "images").mkdir(parents=True)
    (out / "run").mkdir()
    (out / "export").mkdir()
    os.symlink((src / "scene.ply").resolve(), out / "export" / "splat.ply")
    frames = {}
    for v in views:
        name = f"images/{_flat(v.name)}"
        os.symlink(v.image_path.resolve(), out / "data" / name)
        frames[name] = (from_dataparser_frame(v.cam_from_world, T, s), v.camera)
    write_transforms(out / "data" / "transforms.json", frames)
    (out / "run" / "dataparser_transforms.json").write_text(json.dumps({"transform": T.tolist(), "scale": s}))
    write_poses(out / "truth.txt", {f"images/{_flat(v.name)}": rigid_from_matrix(v.cam_from_world) for v in views})
    print(f"{out}: splatfacto run of {len(views)} views (scale {s:.4g})")


def run() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", type=Path, help="A `gsvisloc synth` output folder.")
    p.add_argument("out", type=Path, help="Folder to write (must not exist).")
    p.add_argument("--layout", choices=("colmap", "inria", "splatfacto"), default="colmap")
    p.add_argument("--no-sparse", action="store_true", help="inria: no sparse/0 in the source folder.")
    p.add_argument("--seed", type=int, default=0, help="splatfacto: seed of the dataparser transform.")
    a = p.parse_args()
    if a.out.exists():
        raise SystemExit(f"{a.out}: exists")
    if a.layout == "colmap":
        colmap_layout(a.src, a.out)
    elif a.layout == "inria":
        inria_layout(a.src, a.out, sparse=not a.no_sparse)
    else:
        splatfacto_layout(a.src, a.out, a.seed)


if __name__ == "__main__":
    run()
