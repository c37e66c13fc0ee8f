"""Scenes for training and evaluation: a 3DGS plus posed images with intrinsics.

A scene spec is a folder holding one of these layouts:
- synth output (``synth.json``): ``scene.ply``, ``images/{train,test}``, ``gt_{train,test}.txt``,
  ``sparse/0`` and ``depth/train/*.npy``;
- a COLMAP model ``sparse/0`` (binary or text) with ``images/`` and a 3DGS (``scene.ply``,
  ``point_cloud.ply`` or an INRIA ``point_cloud/iteration_*`` folder); ``sparse_test/0`` holds test views
  when present, else every 8th image (sorted by name) is a test view, as 3DGS papers split;
- a nerfstudio / instant-ngp ``transforms.json`` with the same 3DGS files, split likewise;
- an INRIA training output folder (``cameras.json``, ``cfg_args``, ``point_cloud/iteration_*``), read by
  :func:`stages.datasets.inria.read_inria` (its images are those of cfg_args' ``source_path``).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..datasets.views import View
from ..errors import InputError


@dataclass
class SceneData:
    name: str
    root: Path
    ply: Path
    train: list[View] = field(default_factory=list)
    test: list[View] = field(default_factory=list)


def _colmap_views(model_dir: Path, images: Path) -> list[View]:
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # noqa: BLE001
        raise InputError(f"not a readable COLMAP model ({e})", model_dir) from None
    views = []
    for img in sorted(rec.images.values(), key=lambda i: i.name):
        cam = rec.cameras[img.camera_id]
        views.append(View(img.name, images / img.name, cam, np.asarray(img.cam_from_world().matrix(), np.float64)))
    return views


def _split_every_8th(views: list[View]) -> tuple[list[View], list[View]]:
    return [v for i, v in enumerate(views) if i % 8], [v for i, v in enumerate(views) if i % 8 == 0]


def load_scene_data(spec: str | Path) -> SceneData:
    from ..gaussians import resolve_scene_path

    root = Path(spec)
    if not root.is_dir():
        raise InputError("a scene spec is a folder (synth output, COLMAP model + images, or transforms.json)", root)
    meta = root / "synth.json"
    if meta.is_file():
        from ..geometry import read_poses, read_queries

        info = json.loads(meta.read_text())
        from ..geometry import parse_camera

        cam = parse_camera(info["camera"])
        sd = SceneData(f"{info['kind']}-{info['seed']}", root, root / "scene.ply")
        for split in ("train", "test"):
            poses = read_poses(root / f"gt_{split}.txt")
            for name, r in poses.items():
                depth = root / "depth" / split / (Path(name).stem + ".npy")
                getattr(sd, split).append(View(name, root / "images" / name, cam, np.asarray(r.matrix()),
                                               depth if depth.is_file() else None))
        q = root / "queries_with_intrinsics.txt"
        if q.is_file():
            cams = read_queries(q)
            for v in sd.test:
                v.camera = cams.get(v.name, v.camera)
        return sd
    from ..datasets.inria import is_inria_output, read_inria

    if is_inria_output(root):
        a = read_inria(root)
        return SceneData(a.scene, root, a.scene_ply, a.train, a.test)
    ply = next((p for p in (root / "scene.ply", root / "point_cloud.ply") if p.is_file()), None)
    if ply is None:
        ply = resolve_scene_path(root)  # INRIA output folder
    images = root / "images"
    if (root / "sparse" / "0").is_dir():
        views = _colmap_views(root / "sparse" / "0", images)
        if (root / "sparse_test" / "0").is_dir():
            return SceneData(root.name, root, ply, views, _colmap_views(root / "sparse_test" / "0", images))
    elif (root / "transforms.json").is_file():
        from ..geometry.nerfstudio import read_transforms

        views = [View(n, root / n, cam, M) for n, (M, cam) in sorted(read_transforms(root / "transforms.json").items())]
    else:
        raise InputError("no synth.json, sparse/0 or transforms.json in the scene folder", root)
    train, test = _split_every_8th(views)
    return SceneData(root.name, root, ply, train, test)


def view_orientations(specs) -> tuple[int, int]:
    """(portrait, landscape): how many training views of the scene folders ``specs`` are taller than wide and how
    many wider than tall, by their cameras' width and height (square views count as neither). Reads the cameras
    only, not the images or the 3DGS."""
    portrait = landscape = 0
    for spec in specs:
        for v in load_scene_data(spec).train:
            w, h = int(v.camera.width), int(v.camera.height)
            portrait += h > w
            landscape += w > h
    return portrait, landscape
