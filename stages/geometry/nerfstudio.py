"""nerfstudio / instant-ngp ``transforms.json``: camera-to-world matrices in OpenGL axes -> cam_from_world.

OpenGL cameras look down -z with +y up; COLMAP/OpenCV cameras look down +z with +y down. So
c2w_opencv = c2w_opengl @ diag(1, -1, -1, 1) and cam_from_world = inverse(c2w_opencv). Intrinsics (``fl_x``,
``fl_y``, ``cx``, ``cy``, ``w``, ``h`` and OPENCV distortion ``k1 k2 p1 p2``) are read from the top level or
per frame. Coordinates are used as written (instant-ngp's own loader rescales them; that is not applied).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from .cameras import make_camera

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def _camera(d: dict, path: Path, where: str):
    try:
        w, h = int(d["w"]), int(d["h"])
        fx = float(d["fl_x"])
        fy = float(d.get("fl_y", fx))
        cx, cy = float(d.get("cx", w / 2)), float(d.get("cy", h / 2))
    except KeyError as e:
        raise InputError(f"{where}: missing intrinsic {e.args[0]!r}", path) from None
    dist = [float(d.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2")]
    if any(dist):
        return make_camera("OPENCV", w, h, [fx, fy, cx, cy, *dist])
    return make_camera("PINHOLE", w, h, [fx, fy, cx, cy])


def read_transforms(path: str | Path) -> dict[str, tuple[np.ndarray, "pycolmap.Camera"]]:
    """{name: (cam_from_world (3, 4), camera)}; names are ``file_path`` with a leading ``./`` removed."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        frames = data["frames"]
    except (OSError, ValueError, KeyError) as e:
        raise InputError(f"not a transforms.json with 'frames' ({e})", path) from None
    out = {}
    for i, fr in enumerate(frames):
        try:
            c2w = np.asarray(fr["transform_matrix"], np.float64)
            name = str(fr["file_path"])
        except KeyError as e:
            raise InputError(f"frame {i}: missing {e.args[0]!r}", path) from None
        if c2w.shape != (4, 4) or not np.all(np.isfinite(c2w)):
            raise InputError(f"frame {i}: transform_matrix is not a finite 4x4 matrix", path)
        name = name[2:] if name.startswith("./") else name
        w2c = np.linalg.inv(c2w @ GL_TO_CV)
        out[name] = (w2c[:3], _camera({**data, **fr}, path, f"frame {i}"))
    return out
