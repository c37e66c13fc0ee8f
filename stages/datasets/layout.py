"""The gsvisloc scene folder written by every dataset adapter (see the package docstring)."""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .views import View
from ..errors import InputError


@dataclass
class Adapted:
    """What an adapter read: the views, and optionally an initial point cloud for 3DGS training."""

    dataset: str
    scene: str
    train: list[View]
    test: list[View]
    points_N3: np.ndarray | None = None   # world points (for sparse/0/points3D.txt)
    colors_N3: np.ndarray | None = None   # uint8
    notes: list[str] = field(default_factory=list)
    # name -> function writing a transformed image (undistortion); images without one are linked
    image_writers: dict[str, Callable[[Path], None]] = field(default_factory=dict)
    scene_ply: Path | None = None  # a trained 3DGS that goes with the views (linked as scene.ply)
    extra: dict = field(default_factory=dict)  # more keys for dataset.json (e.g. the frame the poses are in)


def _check_names(views: list[View], where: str) -> None:
    seen = set()
    for v in views:
        n = v.name
        if not n or any(c.isspace() for c in n) or n.startswith("/") or ".." in Path(n).parts:
            raise InputError(f"{where}: image name {n!r} has whitespace or leaves the image folder")
        if n in seen:
            raise InputError(f"{where}: image {n!r} listed twice")
        seen.add(n)


def _colmap_model(views: list[View], points, colors):
    import pycolmap

    from ..geometry import camera_to_text, rigid_from_matrix

    rec = pycolmap.Reconstruction()
    cam_ids: dict[str, int] = {}
    for image_id, v in enumerate(views, start=1):
        key = camera_to_text(v.camera)
        if key not in cam_ids:
            cam = pycolmap.Camera(model=v.camera.model.name, width=v.camera.width, height=v.camera.height,
                                  params=list(v.camera.params), camera_id=len(cam_ids) + 1)
            rec.add_camera_with_trivial_rig(cam)
            cam_ids[key] = cam.camera_id
        im = pycolmap.Image(name=v.name, camera_id=cam_ids[key], image_id=image_id)
        rec.add_image_with_trivial_frame(im, rigid_from_matrix(v.cam_from_world))
    if points is not None:
        for p, c in zip(np.asarray(points, np.float64), np.asarray(colors, np.uint8)):
            rec.add_point3D(p, pycolmap.Track(), c)
    return rec


def _place_image(v: View, dst: Path, writer, copy: bool) -> None:
    if dst.exists() or dst.is_symlink():
        dst.unlink()
    dst.parent.mkdir(parents=True, exist_ok=True)
    if writer is not None:
        writer(dst)
    elif copy:
        shutil.copyfile(v.image_path, dst)
    else:
        os.symlink(os.path.abspath(v.image_path), dst)


def write_layout(a: Adapted, out: str | Path, copy_images: bool = False, overwrite: bool = False,
                 progress: Callable[[int, int], None] | None = None) -> dict:
    """Write the scene folder for ``a`` into ``out``; returns the summary also stored as dataset.json."""
    from ..geometry import rigid_from_matrix, write_poses, write_queries

    out = Path(out)
    if (out / "dataset.json").exists() and not overwrite:
        raise InputError("holds an adapted dataset already; pass --overwrite to replace it", out)
    if not a.train:
        raise InputError(f"{a.dataset} {a.scene}: no training views found")
    _check_names(a.train + a.test, f"{a.dataset} {a.scene}")
    for v in a.train + a.test:
        if v.name not in a.image_writers and not Path(v.image_path).is_file():
            raise InputError("image listed by the dataset is missing", v.image_path)
    out.mkdir(parents=True, exist_ok=True)
    views = a.train + a.test
    for k, v in enumerate(views):
        _place_image(v, out / "images" / v.name, a.image_writers.get(v.name), copy_images)
        if progress:
            progress(k + 1, len(views))
    for sub, vs, pts in (("sparse/0", a.train, a.points_N3), ("sparse_test/0", a.test, None)):
        d = out / sub
        if d.exists():
            shutil.rmtree(d)
        d.mkdir(parents=True)
        if vs:
            _colmap_model(vs, pts, a.colors_N3).write_text(str(d))
    poses = lambda vs: {v.name: rigid_from_matrix(v.cam_from_world) for v in vs}  # noqa: E731
    write_poses(out / "gt_train.txt", poses(a.train))
    write_poses(out / "gt_test.txt", poses(a.test))
    write_queries(out / "queries_with_intrinsics.txt", {v.name: v.camera for v in a.test})
    nxt = "train a 3DGS on this folder (images/ + sparse/0) and save it as scene.ply here"
    if a.scene_ply is not None:
        dst = out / "scene.ply"
        if dst.exists() or dst.is_symlink():
            dst.unlink()
        os.symlink(os.path.abspath(a.scene_ply), dst)
        nxt = f"gsvisloc train --scenes {out} -o RUN, then gsvisloc localize --scene {dst} --model RUN/last.safetensors"
    summary = {"format": "gsvisloc_dataset", "schema_version": 1, "dataset": a.dataset, "scene": a.scene,
               "train_views": len(a.train), "test_views": len(a.test),
               "init_points": 0 if a.points_N3 is None else int(len(a.points_N3)), "notes": a.notes,
               **a.extra, "next": nxt}
    (out / "dataset.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image file from its header (PIL reads no pixels for this)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, UnidentifiedImageError):
        raise InputError("not a readable image", path) from None
