"""A nerfstudio splatfacto model: the PLY of ``ns-export gaussian-splat`` with the run's data and transforms.

nerfstudio trains in its *dataparser frame*: its nerfstudio dataparser orients and centres the cameras of
``transforms.json`` (the 3 x 4 ``transform``) and then scales their positions (``scale``), and saves both in
the run folder as ``dataparser_transforms.json``. A point ``x`` of transforms.json's frame is ``s (A x + b)``
there (``[A | b]`` the transform). ``ns-export gaussian-splat`` writes ``model.means``, scales and quaternions
as they are, so the exported PLY is in that dataparser frame (nerfstudio's exporter applies no transform; a
pull request to export in the data frame, nerfstudio #2951, was not merged since the SH coefficients would
have to be rotated too).

So the cameras are moved into the PLY's frame here, never the Gaussians: a camera with rotation R (camera from
world) and centre C in transforms.json's frame has rotation ``R A^T`` and centre ``s (A C + b)`` in the PLY's
frame, with unchanged intrinsics (depths scale by s, projections do not change). Positions and errors are then
in dataparser units: one transforms.json unit is ``s`` of them, which ``dataset.json`` records
(``units_per_source_unit``) for ``evaluate --units-per-metre``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .views import View
from ..errors import InputError
from .layout import Adapted


def read_dataparser_transforms(path: str | Path) -> tuple[np.ndarray, float]:
    """(the (3, 4) orient-and-centre transform, the scale) of nerfstudio's dataparser_transforms.json."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        T = np.asarray(doc["transform"], np.float64)
        s = float(doc["scale"])
    except OSError as e:
        raise InputError(f"cannot read ({e.strerror})", path) from None
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(f"not a dataparser_transforms.json with 'transform' and 'scale' ({e})", path) from None
    if T.shape == (4, 4):
        T = T[:3]
    if T.shape != (3, 4) or not np.isfinite(T).all() or not np.isfinite(s) or s <= 0:
        raise InputError("'transform' must be a finite 3 x 4 matrix and 'scale' a positive number", path)
    A = T[:, :3]
    if np.abs(A @ A.T - np.eye(3)).max() > 1e-5 or np.linalg.det(A) < 0:
        raise InputError("'transform' is not a rotation and translation", path)
    return T, s


def to_dataparser_frame(cam_from_world: np.ndarray, T: np.ndarray, s: float) -> np.ndarray:
    """A camera's cam_from_world (3, 4) in transforms.json's frame -> in the dataparser (exported PLY's) frame."""
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    A, b = T[:, :3], T[:, 3]
    C = -R.T @ t
    R2 = R @ A.T
    C2 = s * (A @ C + b)
    return np.concatenate([R2, (-R2 @ C2)[:, None]], 1)


def from_dataparser_frame(cam_from_world: np.ndarray, T: np.ndarray, s: float) -> np.ndarray:
    """The inverse of :func:`to_dataparser_frame`."""
    R2, t2 = cam_from_world[:, :3], cam_from_world[:, 3]
    A, b = T[:, :3], T[:, 3]
    C2 = -R2.T @ t2
    R = R2 @ A
    C = A.T @ (C2 / s - b)
    return np.concatenate([R, (-R @ C)[:, None]], 1)


def read_splatfacto(ply: str | Path, data: str | Path, dataparser_transforms: str | Path) -> Adapted:
    """The views of ``data``/transforms.json moved into the frame of the exported ``ply``; every 8th (by name)
    held out."""
    from ..geometry.nerfstudio import read_transforms

    ply, data, dpt = Path(ply), Path(data), Path(dataparser_transforms)
    if not ply.is_file():
        raise InputError("no such PLY (the output of ns-export gaussian-splat)", ply)
    tj = data / "transforms.json" if data.is_dir() else data
    if not tj.is_file():
        raise InputError("no transforms.json here (the --data folder nerfstudio trained on)", data)
    if dpt.is_dir():
        dpt = dpt / "dataparser_transforms.json"
    T, s = read_dataparser_transforms(dpt)
    views = []
    for name, (M, cam) in sorted(read_transforms(tj).items()):
        views.append(View(name, tj.parent / name, cam, to_dataparser_frame(M, T, s)))
    if not views:
        raise InputError("transforms.json lists no frames", tj)
    notes = [f"3DGS: {ply}", f"poses moved into the PLY's frame (nerfstudio's dataparser frame; scale {s:.6g} "
             f"per transforms.json unit: evaluate with --units-per-metre {s:.6g} if transforms.json is metric)",
             "every 8th view (by name) held out"]
    extra = {"frame": "nerfstudio dataparser (the exported PLY's)", "units_per_source_unit": s,
             "dataparser_transform": T.tolist()}
    return Adapted("splatfacto", tj.parent.resolve().name, [v for i, v in enumerate(views) if i % 8],
                   [v for i, v in enumerate(views) if i % 8 == 0], notes=notes, scene_ply=ply, extra=extra)
