"""nerfstudio / instant-ngp ``transforms.json``: camera-to-world matrices in OpenGL axes -> cam_from_world.

OpenGL cameras look down -z with +y up; COLMAP/OpenCV cameras look down +z with +y down. So
c2w_opencv = c2w_opengl @ diag(1, -1, -1, 1) and cam_from_world = inverse(c2w_opencv). Intrinsics (``fl_x``,
``fl_y``, ``cx``, ``cy``, ``w``, ``h`` and OPENCV distortion ``k1 k2 p1 p2``, or ``k1 k2 k3 k4`` when
``camera_model`` is ``OPENCV_FISHEYE``, as ScanNet++ writes) are read from the top level or per frame. Coordinates are used as written (instant-ngp's own loader rescales them; that is not applied).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from .cameras import make_camera

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def camera_from_json(d: dict, path: Path, where: str):
    try:
        w, h = int(d["w"]), int(d["h"])
        fx = float(d["fl_x"])
        fy = float(d.get("fl_y", fx))
        cx, cy = float(d.get("cx", w / 2)), float(d.get("cy", h / 2))
    except KeyError as e:
        raise InputError(f"{where}: missing intrinsic {e.args[0]!r}", path) from None
    if d.get("camera_model") == "OPENCV_FISHEYE":
        return make_camera("OPENCV_FISHEYE", w, h, [fx, fy, cx, cy, *(float(d.get(k, 0.0)) for k in ("k1", "k2", "k3", "k4"))])
    dist = [float(d.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2")]
    if any(dist):
        return make_camera("OPENCV", w, h, [fx, fy, cx, cy, *dist])
    return make_camera("PINHOLE", w, h, [fx, fy, cx, cy])


def read_transforms(path: str | Path, key: str = "frames", skip_bad: bool = False
                    ) -> dict[str, tuple[np.ndarray, "pycolmap.Camera"]]:
    """{name: (cam_from_world (3, 4), camera)} of the frames under ``key`` (ScanNet++ keeps its test views
    under ``test_frames``); names are ``file_path`` with a leading ``./`` removed. ``skip_bad`` leaves out
    frames marked ``"is_bad": true`` (ScanNet++)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        frames = data[key] if key == "frames" else data.get(key, [])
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
        if skip_bad and fr.get("is_bad"):
            continue
        name = name[2:] if name.startswith("./") else name
        w2c = np.linalg.inv(c2w @ GL_TO_CV)
        out[name] = (w2c[:3], camera_from_json({**data, **fr}, path, f"frame {i}"))
    return out


def transform_matrix(cam_from_world) -> np.ndarray:
    """cam_from_world (3, 4) -> nerfstudio ``transform_matrix`` (4, 4 camera-to-world, OpenGL axes): the
    inverse of what :func:`read_transforms` does (diag(1, -1, -1, 1) is its own inverse)."""
    M = np.eye(4)
    M[:3] = np.asarray(cam_from_world, np.float64)[:3]
    return np.linalg.inv(M) @ GL_TO_CV


def write_transforms(path: str | Path, frames: dict, test_frames: dict | None = None, extra: dict | None = None
                     ) -> Path:
    """{name: (cam_from_world, camera)} -> a transforms.json with per-frame PINHOLE/OPENCV/OPENCV_FISHEYE
    intrinsics (as nerfstudio reads them); ``test_frames`` go under that key, as ScanNet++ keeps them."""
    from ..artifacts.atomic import atomic_path

    doc = dict(extra or {})
    doc["frames"] = _frames_json(frames)
    if test_frames is not None:
        doc["test_frames"] = _frames_json(test_frames)
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def _frames_json(frames: dict) -> list[dict]:
    out = []
    for name, (M, cam) in frames.items():
        p = [float(x) for x in cam.params]
        model = cam.model.name
        fr = {"file_path": name, "transform_matrix": transform_matrix(M).tolist(), "w": cam.width, "h": cam.height}
        if model in ("PINHOLE", "OPENCV", "OPENCV_FISHEYE"):
            fr.update(fl_x=p[0], fl_y=p[1], cx=p[2], cy=p[3])
            names = {"OPENCV": ("k1", "k2", "p1", "p2"), "OPENCV_FISHEYE": ("k1", "k2", "k3", "k4")}.get(model, ())
            fr.update(dict(zip(names, p[4:])))
            if model == "OPENCV_FISHEYE":
                fr["camera_model"] = model
        else:
            raise InputError(f"camera model {model} has no transforms.json form (PINHOLE, OPENCV, OPENCV_FISHEYE)")
        out.append(fr)
    return out
