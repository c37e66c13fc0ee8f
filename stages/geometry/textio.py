"""hloc text formats.

- query list (``queries_with_intrinsics.txt``): ``name MODEL W H params...`` per line
- results / poses: ``name qw qx qy qz tx ty tz`` per line (cam_from_world)

Blank lines and lines starting with ``#`` are skipped. Names are paths relative to the image folder and may
not contain whitespace; they must stay inside that folder (no absolute path, no ``..``, ``.`` or empty
component), since they are joined to it for reading images and writing pictures and become HDF5 group paths.
Every reader fault is an InputError naming the file and the line.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from .cameras import camera_to_text, parse_camera
from .poses import rigid_from_wxyz_t, wxyz_t_from_rigid


def _lines(path: Path):
    try:
        text = path.read_text()
    except OSError as e:
        raise InputError(f"cannot read ({e.strerror})", path) from None
    except UnicodeDecodeError:
        raise InputError("not a text file", path) from None
    for num, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if s and not s.startswith("#"):
            yield num, s.split()


def name_fault(name: str) -> str | None:
    """Why ``name`` is not a plain relative path inside the image folder (None when it is one)."""
    if not name or any(c.isspace() for c in name):
        return "is empty or contains whitespace"
    if name.startswith(("/", "\\")) or re.match(r"[A-Za-z]:[\\/]", name):
        return "is an absolute path; names are relative to the image folder"
    parts = name.replace("\\", "/").split("/")
    if ".." in parts:
        return "escapes the image folder ('..')"
    if any(p in ("", ".") for p in parts):
        return "has an empty or '.' path component"
    return None


def _check_name(name: str, path: Path, num: int, seen: set) -> None:
    fault = name_fault(name)
    if fault:
        raise InputError(f"line {num}: name {name!r} {fault}", path)
    if name in seen:
        raise InputError(f"line {num}: duplicate name {name!r}", path)
    seen.add(name)


def read_queries(path: str | Path) -> dict[str, "pycolmap.Camera"]:
    """``name MODEL W H params...`` lines -> {name: camera}, in file order."""
    path = Path(path)
    out, seen = {}, set()
    for num, words in _lines(path):
        if len(words) < 5:
            raise InputError(f"line {num}: expected 'name MODEL W H params...', got {' '.join(words)!r}", path)
        _check_name(words[0], path, num, seen)
        try:
            out[words[0]] = parse_camera(words[1:])
        except InputError as e:
            raise InputError(f"line {num}: {e}", path) from None
    return out


def write_queries(path: str | Path, queries: dict) -> Path:
    from ..artifacts.atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text("".join(f"{name} {camera_to_text(cam)}\n" for name, cam in queries.items()))
    return path


def read_poses(path: str | Path) -> dict[str, "pycolmap.Rigid3d"]:
    """``name qw qx qy qz tx ty tz`` lines -> {name: cam_from_world}, in file order."""
    path = Path(path)
    out, seen = {}, set()
    for num, words in _lines(path):
        if len(words) != 8:
            raise InputError(f"line {num}: expected 'name qw qx qy qz tx ty tz' (8 fields), got {len(words)}", path)
        _check_name(words[0], path, num, seen)
        try:
            vals = np.array([float(w) for w in words[1:]])
            if not np.all(np.isfinite(vals)):
                raise ValueError("non-finite value")
            out[words[0]] = rigid_from_wxyz_t(vals[:4], vals[4:])
        except ValueError as e:
            raise InputError(f"line {num}: {e}", path) from None
    return out


def format_pose(rigid) -> str:
    q, t = wxyz_t_from_rigid(rigid)
    return " ".join(repr(float(v)) for v in [*q, *t])


def write_poses(path: str | Path, poses: dict) -> Path:
    from ..artifacts.atomic import atomic_path

    for name in poses:
        if not name or any(c.isspace() for c in name):
            raise InputError(f"image name {name!r} contains whitespace; hloc files cannot hold it", path)
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text("".join(f"{name} {format_pose(r)}\n" for name, r in poses.items()))
    return path
