"""Rendering posed views to files: the stage behind ``gsvisloc render`` (and a helper for ``synth``).

Images are 8-bit PNG/JPEG (sRGB values as rendered, clipped to [0, 1] and rounded); depth maps are
float32 ``.npy`` of the expected camera-z depth, 0 where nothing was rendered. Every write is atomic.
Batch names are hloc names (``seq-01/frame-000000.color.png``): '/' makes subfolders.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Callable

import numpy as np

from ..artifacts.atomic import atomic_path
from ..errors import InputError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True)
class RenderConfig:
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    backend: str = "auto"  # auto | cpu | gsplat


def load_scene_gaussians(path: str | Path):
    """Gaussians from an INRIA .ply, a .splat, an INRIA output folder or a prep-gs scene.h5."""
    path = Path(path)
    if path.suffix.lower() in (".h5", ".hdf5"):
        from ..prep_gs import load_scene

        return load_scene(path)[0]
    from ..gaussians import load_gaussians

    return load_gaussians(path)


def parse_background(text: str) -> tuple[float, float, float]:
    """``"R,G,B"`` with values in [0, 1] -> a tuple of three floats."""
    try:
        vals = tuple(float(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(0.0 <= v <= 1.0 for v in vals):
        raise InputError(f"--background {text!r} is not 'R,G,B' with three numbers in [0, 1]")
    return vals  # type: ignore[return-value]


def parse_pose(text: str):
    """``"qw qx qy qz tx ty tz"`` (cam_from_world) -> pycolmap.Rigid3d."""
    from ..geometry import rigid_from_wxyz_t

    try:
        vals = np.array([float(v) for v in text.replace(",", " ").split()])
    except ValueError:
        vals = np.zeros(0)
    if vals.shape != (7,) or not np.all(np.isfinite(vals)):
        raise InputError(f"--pose {text!r} is not 'qw qx qy qz tx ty tz' (seven numbers)")
    if np.linalg.norm(vals[:4]) < 1e-12:
        raise InputError(f"--pose {text!r}: the quaternion is zero, not a rotation")
    try:
        return rigid_from_wxyz_t(vals[:4], vals[4:])
    except ValueError as e:
        raise InputError(f"--pose {text!r}: {e}") from None


def parse_shard(text: str | None) -> tuple[int, int]:
    """``"K/N"`` (1 <= K <= N) -> (K, N); None -> (1, 1)."""
    if text is None:
        return 1, 1
    try:
        k, n = (int(v) for v in text.split("/"))
    except ValueError:
        k = n = 0
    if not 1 <= k <= n:
        raise InputError(f"--shard {text!r} is not K/N with 1 <= K <= N")
    return k, n


def view_path(out_dir: Path, name: str, suffix: str) -> Path:
    """``out_dir/name`` with its extension replaced by ``suffix``; a name may not leave ``out_dir``."""
    pure = PurePosixPath(name)
    if pure.is_absolute() or ".." in pure.parts or not pure.name:
        raise InputError(f"view name {name!r} is not a relative path inside the output folder")
    return out_dir.joinpath(*pure.parts).with_suffix(suffix)


def check_suffix(path: Path, allowed: tuple[str, ...]) -> None:
    suffix = Path(path).suffix
    if suffix.lower() not in allowed:
        raise InputError(f"file type {suffix or '(none)'!r} not supported here; use {', '.join(allowed)}", path)


def to_uint8(rgb_HW3: np.ndarray) -> np.ndarray:
    return np.round(np.clip(rgb_HW3, 0.0, 1.0) * 255.0).astype(np.uint8)


def write_image(path: str | Path, rgb_HW3: np.ndarray) -> Path:
    """RGB float image in [0, 1] -> 8-bit PNG/JPEG (by the suffix), written atomically."""
    import cv2

    path = Path(path)
    check_suffix(path, IMAGE_SUFFIXES)
    ok, buf = cv2.imencode(path.suffix.lower(), np.ascontiguousarray(to_uint8(rgb_HW3)[..., ::-1]))  # cv2 is BGR
    if not ok:
        raise RuntimeError(f"cv2 could not encode {path}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())
    return path


def write_depth(path: str | Path, depth_HW: np.ndarray) -> Path:
    """float32 depth map -> ``.npy``, written atomically."""
    path = Path(path)
    check_suffix(path, (".npy",))
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, np.asarray(depth_HW, np.float32))
    return path


def render_to_files(cfg: RenderConfig, g, camera, cam_from_world, image: Path,
                    depth: Path | None = None) -> dict:
    """Render one view and write it; returns a JSON-ready record."""
    from . import render

    check_suffix(image, IMAGE_SUFFIXES)
    if depth is not None:
        check_suffix(depth, (".npy",))
    t0 = time.perf_counter()
    out = render(g, camera, cam_from_world, background=cfg.background, backend=cfg.backend)
    seconds = time.perf_counter() - t0
    write_image(image, out.rgb_HW3)
    if depth is not None:
        write_depth(depth, out.depth_HW)
    return {"image": str(image), "depth": None if depth is None else str(depth), "skipped": False,
            "seconds": round(seconds, 4), "coverage": float((out.alpha_HW > 0.5).mean()), "notes": out.notes}


def run_views(cfg: RenderConfig, scene: str | Path, views: dict, out_dir: str | Path,
              depth_dir: str | Path | None = None, image_suffix: str = ".png", overwrite: bool = False, shard: tuple[int, int] = (1, 1),
              progress: Callable[[int, int], None] | None = None) -> dict:
    """Render ``views`` ({name: (camera, cam_from_world)}) of ``scene`` to ``out_dir/name`` (+ depth).

    Views whose files exist are skipped unless ``overwrite``; ``shard`` (K, N) takes every N-th view by
    sorted name, starting at the K-th, for array jobs.
    """
    out_dir = Path(out_dir)
    depth_dir = None if depth_dir is None else Path(depth_dir)
    names = sorted(views)[shard[0] - 1::shard[1]]
    targets = {n: (view_path(out_dir, n, image_suffix), None if depth_dir is None else view_path(depth_dir, n, ".npy"))
               for n in names}
    todo = [n for n in names if overwrite or not all(p is None or p.exists() for p in targets[n])]
    records = {n: {"image": str(targets[n][0]), "skipped": True} for n in names if n not in todo}
    g = load_scene_gaussians(scene) if todo else None
    for i, name in enumerate(todo):
        camera, pose = views[name]
        records[name] = render_to_files(cfg, g, camera, pose, *targets[name])
        if progress is not None:
            progress(i + 1, len(todo))
    return {"scene": str(scene), "out_dir": str(out_dir), "num_views": len(names), "num_rendered": len(todo),
            "num_skipped": len(names) - len(todo), "num_gaussians": None if g is None else len(g),
            "views": {n: records[n] for n in names}}
