"""3DGS scenes: INRIA PLY and .splat I/O, activations."""
from __future__ import annotations

import re
from pathlib import Path

from ..errors import InputError
from .model import SH_C0, Gaussians, activate, deactivate, sh_degree_from_count
from .ply import VertexTable, read_ply, write_ply
from .splat import read_splat, write_splat

__all__ = ["SH_C0", "Gaussians", "VertexTable", "activate", "deactivate", "load_gaussians", "load_gaussians_shared",
           "read_ply", "read_splat", "resolve_scene_path", "sh_degree_from_count", "write_ply", "write_splat"]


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
        if m and d.is_dir():
            iters.append((int(m.group(1)), d))  # compared as numbers: iteration_30000 after iteration_7000
    if not iters:
        raise InputError("folder holds no point_cloud.ply nor point_cloud/iteration_*/point_cloud.ply", path)
    last = max(iters)[1]
    if not (last / "point_cloud.ply").is_file():  # an interrupted save: do not fall back to an older model silently
        raise InputError(f"the latest iteration folder {last.name} holds no point_cloud.ply (an interrupted "
                         f"save?); remove it or name the .ply you want", last)
    return last / "point_cloud.ply"


def load_gaussians(path: str | Path) -> Gaussians:
    """The Gaussians of a .ply, .splat or INRIA output folder that can be rendered: rows with a non-finite
    value or a degenerate scale or rotation (see :func:`.model.degenerate_raw`) are left out, with a note,
    since the rasterizer would turn them into NaN pixels or out-of-range tile indices."""
    import numpy as np

    from .model import degenerate_raw

    path = resolve_scene_path(path)
    if path.suffix.lower() == ".splat":
        g = read_splat(path)
        with np.errstate(invalid="ignore"):
            ok = (np.isfinite(g.means_N3).all(1) & np.isfinite(g.scales_N3).all(1) & (g.scales_N3 > 0).all(1)
                  & np.isfinite(g.opacities_N))
    else:
        table = VertexTable(path)
        block = table.block(slice(None))  # (N, U) raw values
        used = table.layout.used
        s0, r0 = used.index("scale_0"), used.index("rot_0")
        ok = np.isfinite(block).all(1) & ~degenerate_raw(block[:, s0:s0 + 3], block[:, r0:r0 + 4])
        if ok.all():
            return table.gaussians(block, np.arange(table.count, dtype=np.int64))
        rows = np.flatnonzero(ok)
        g = table.gaussians(block[rows], rows)
        g.notes.append(f"left out {int((~ok).sum()):,} non-finite or degenerate Gaussians")
        return g
    if ok.all():
        return g
    out = g.subset(ok)
    out.notes.append(f"left out {int((~ok).sum()):,} non-finite or degenerate Gaussians")
    return out


_SHARED: dict = {}


def load_gaussians_shared(path: str | Path) -> Gaussians:
    """:func:`load_gaussians`, kept in this process for the next stage that reads the same file (``localize``'s PnP,
    guided match, refinement and retry each render the scene), one scene at a time; its arrays are read-only, so
    that no reader can change what the next one gets. :func:`clear_shared` lets it go."""
    import numpy as np

    path = resolve_scene_path(path)
    st = path.stat()
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    if key not in _SHARED:
        _SHARED.clear()
        g = load_gaussians(path)
        for value in vars(g).values():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
        _SHARED[key] = g
    return _SHARED[key]


def clear_shared() -> None:
    _SHARED.clear()
