"""3DGS scenes: INRIA PLY and .splat I/O, activations."""
from __future__ import annotations

import re
from pathlib import Path

from ..errors import InputError
from .model import SH_C0, Gaussians, activate, deactivate, sh_degree_from_count
from .ply import VertexTable, read_ply, write_ply
from .splat import read_splat, write_splat

__all__ = ["SH_C0", "Gaussians", "VertexTable", "activate", "deactivate", "load_gaussians", "read_ply",
           "read_splat", "resolve_scene_path", "sh_degree_from_count", "write_ply", "write_splat"]


def resolve_scene_path(path: str | Path) -> Path:
    """A scene file from a path: a .ply/.splat file, or an INRIA output folder (latest iteration)."""
    path = Path(path)
    if not path.exists():
        raise InputError("no such file or folder", path)
    if path.is_file():
        return path
    if (path / "point_cloud.ply").is_file():
        return path / "point_cloud.ply"
    iters = []
    for d in (path / "point_cloud").glob("iteration_*"):
        m = re.fullmatch(r"iteration_(\d+)", d.name)
        if m and (d / "point_cloud.ply").is_file():
            iters.append((int(m.group(1)), d / "point_cloud.ply"))
    if not iters:
        raise InputError("folder holds no point_cloud.ply nor point_cloud/iteration_*/point_cloud.ply", path)
    return max(iters)[1]


def load_gaussians(path: str | Path) -> Gaussians:
    """All Gaussians of a .ply, .splat or INRIA output folder."""
    path = resolve_scene_path(path)
    if path.suffix.lower() == ".splat":
        return read_splat(path)
    return read_ply(path)
