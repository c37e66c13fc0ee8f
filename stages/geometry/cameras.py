"""COLMAP cameras (through pycolmap) and their one-line text form ``MODEL W H params...``.

Pixel (i, j) has its centre at (i + 0.5, j + 0.5): u = fx * X / Z + cx, as in COLMAP.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..errors import InputError


@lru_cache(maxsize=None)
def model_param_names() -> dict[str, tuple[str, ...]]:
    """Every COLMAP camera model pycolmap knows -> the names of its parameters."""
    import pycolmap

    out = {}
    for name in dir(pycolmap.CameraModelId):
        if name.startswith("_") or name in ("INVALID", "name", "value"):
            continue
        cam = pycolmap.Camera.create_from_model_name(0, name, 1.0, 1, 1)
        out[name] = tuple(p.strip() for p in cam.params_info.split(","))
    return out


def make_camera(model: str, width: int, height: int, params) -> "pycolmap.Camera":
    """A validated pycolmap camera; raises InputError on an unknown model or a wrong parameter count."""
    import pycolmap

    models = model_param_names()
    if model not in models:
        raise InputError(f"unknown camera model {model!r}; known: {', '.join(sorted(models))}")
    params = [float(p) for p in params]
    want = models[model]
    if len(params) != len(want):
        raise InputError(f"camera model {model} takes {len(want)} parameters ({', '.join(want)}), got {len(params)}")
    if width <= 0 or height <= 0:
        raise InputError(f"camera size {width}x{height} is not positive")
    if not np.all(np.isfinite(params)):
        raise InputError(f"camera parameters {params} are not finite")
    return pycolmap.Camera(model=model, width=int(width), height=int(height), params=params)


def parse_camera(text: str | list[str]) -> "pycolmap.Camera":
    """``"PINHOLE 640 480 525 525 320 240"`` (or its words) -> pycolmap.Camera."""
    words = text.split() if isinstance(text, str) else list(text)
    if len(words) < 4:
        raise InputError(f"camera {' '.join(words)!r} is not 'MODEL WIDTH HEIGHT PARAMS...'")
    try:
        width, height = int(words[1]), int(words[2])
        params = [float(w) for w in words[3:]]
    except ValueError:
        raise InputError(f"camera {' '.join(words)!r}: width and height must be integers, params numbers") from None
    return make_camera(words[0], width, height, params)


def camera_to_text(cam) -> str:
    """pycolmap.Camera -> ``MODEL W H params...`` (shortest round-tripping floats)."""
    return " ".join([cam.model.name, str(cam.width), str(cam.height)] + [repr(float(p)) for p in cam.params])


def pinhole_intrinsics(cam) -> tuple[np.ndarray, list[str]]:
    """The 3x3 K of a camera's pinhole part, and a note when distortion parameters were left out."""
    K = np.asarray(cam.calibration_matrix(), np.float64)
    notes = []
    extra = list(cam.extra_params_idxs())
    if extra and np.any(np.asarray(cam.params)[extra] != 0):
        notes.append(f"camera model {cam.model.name}: distortion parameters ignored, pinhole part used")
    return K, notes


# single-focal models and the two-focal model that holds them exactly (extra parameters zero-padded)
_TWO_FOCAL = {"SIMPLE_PINHOLE": "PINHOLE", "SIMPLE_RADIAL": "OPENCV", "RADIAL": "OPENCV",
              "SIMPLE_RADIAL_FISHEYE": "OPENCV_FISHEYE", "RADIAL_FISHEYE": "OPENCV_FISHEYE"}


def scaled_camera(cam, new_width: int, new_height: int):
    """The camera of the same view resized to new_width x new_height (the aspect may change).

    Distortion acts on normalized coordinates, so only focal lengths and principal point scale. A
    single-focal model resized anisotropically becomes its two-focal equivalent (SIMPLE_RADIAL -> OPENCV
    with k2 = p1 = p2 = 0, ...), which is exact.
    """
    sx, sy = new_width / cam.width, new_height / cam.height
    model, params = cam.model.name, np.array(cam.params, np.float64)
    f_idx, c_idx = list(cam.focal_length_idxs()), list(cam.principal_point_idxs())
    if len(f_idx) == 1 and abs(sx - sy) > 1e-12:
        if model not in _TWO_FOCAL:
            raise InputError(f"camera model {model} cannot be resized anisotropically")
        f, extra = params[f_idx[0]], params[list(cam.extra_params_idxs())]
        model = _TWO_FOCAL[model]
        n_extra = len(model_param_names()[model]) - 4
        params = np.concatenate([[f, f], params[c_idx], extra, np.zeros(n_extra - len(extra))])
        f_idx, c_idx = [0, 1], [2, 3]
    params[f_idx[0]] *= sx
    if len(f_idx) > 1:
        params[f_idx[1]] *= sy
    params[c_idx[0]] *= sx
    params[c_idx[1]] *= sy
    return make_camera(model, new_width, new_height, params)


def project(cam, cam_from_world, points_N3) -> tuple[np.ndarray, np.ndarray]:
    """World points -> (pixel coordinates (N, 2) through the camera model, distortion included; in-front
    mask (N,)). Points behind the camera get NaN coordinates."""
    M = np.asarray(cam_from_world, np.float64)[:3]
    Xc = np.asarray(points_N3, np.float64) @ M[:, :3].T + M[:, 3]
    front = Xc[:, 2] > 1e-9
    uv = np.full((len(Xc), 2), np.nan)
    if front.any():
        uv[front] = np.asarray(cam.img_from_cam(np.ascontiguousarray(Xc[front])), np.float64)
    return uv, front


_BIN_CAMERA = np.dtype([("camera_id", "<i4"), ("model_id", "<i4"), ("width", "<u8"), ("height", "<u8")])


def read_colmap_cameras(path) -> dict[int, "pycolmap.Camera"]:
    """A COLMAP ``cameras.bin`` or ``cameras.txt`` on its own (pycolmap reads only whole models; datasets
    such as LLFF ship cameras.bin without images.bin). -> {camera_id: camera}."""
    import pycolmap

    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        raise InputError("no such cameras file", path)
    out = {}
    if path.suffix == ".txt":
        for num, line in enumerate(path.read_text().splitlines(), 1):
            w = line.split()
            if not w or w[0].startswith("#"):
                continue
            try:
                cam = parse_camera(w[1:])
                cam.camera_id = int(w[0])
            except (InputError, ValueError) as e:
                raise InputError(f"line {num}: {e}", path) from None
            out[cam.camera_id] = cam
        return out
    data = path.read_bytes()
    try:
        (n,) = np.frombuffer(data, "<u8", 1, 0)
        off = 8
        for _ in range(int(n)):
            head = np.frombuffer(data, _BIN_CAMERA, 1, off)[0]
            off += _BIN_CAMERA.itemsize
            model = pycolmap.CameraModelId(int(head["model_id"])).name
            k = len(model_param_names()[model])
            params = np.frombuffer(data, "<f8", k, off)
            off += 8 * k
            cam = make_camera(model, int(head["width"]), int(head["height"]), params)
            cam.camera_id = int(head["camera_id"])
            out[cam.camera_id] = cam
    except (ValueError, IndexError, KeyError) as e:
        raise InputError(f"not a COLMAP cameras.bin ({e})", path) from None
    if off != len(data):
        raise InputError(f"{len(data) - off} bytes after the last camera: not a COLMAP cameras.bin", path)
    return out
