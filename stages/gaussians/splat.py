"""The 32-byte ``.splat`` format of web viewers (antimatter15/splat and others).

Each record: position 3 x float32, scale 3 x float32 (linear), colour RGBA 4 x uint8 (RGB is the
degree-0 colour 0.5 + SH_C0 * f_dc, A the activated opacity), rotation 4 x uint8 (wxyz, q * 128 + 128).
No header; SH degree 0. The format is lossy: colour, opacity and rotation are quantized to 8 bits.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .model import SH_C0, Gaussians, normalize_quats

SPLAT_DTYPE = np.dtype([("pos", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rot", "u1", 4)])
assert SPLAT_DTYPE.itemsize == 32


def read_splat(path: str | Path) -> Gaussians:
    path = Path(path)
    size = path.stat().st_size
    if size == 0 or size % SPLAT_DTYPE.itemsize:
        raise InputError(f".splat size {size:,} bytes is not a positive multiple of 32", path)
    rec = np.fromfile(path, dtype=SPLAT_DTYPE)
    rgb = rec["rgba"][:, :3].astype(np.float32) / 255.0
    dc = (rgb - 0.5) / SH_C0
    rot = (rec["rot"].astype(np.float32) - 128.0) / 128.0
    return Gaussians(
        means_N3=rec["pos"].astype(np.float32),
        quats_N4=normalize_quats(rot),
        scales_N3=rec["scale"].astype(np.float32),
        opacities_N=rec["rgba"][:, 3].astype(np.float32) / 255.0,
        sh_NK3=dc[:, None, :].astype(np.float32),
    )


def write_splat(path: str | Path, g: Gaussians) -> Path:
    from ..artifacts.atomic import atomic_path

    rec = np.zeros(len(g), SPLAT_DTYPE)
    rec["pos"] = g.means_N3
    rec["scale"] = g.scales_N3
    rgb = np.clip(SH_C0 * g.sh_NK3[:, 0, :] + 0.5, 0.0, 1.0)
    rec["rgba"][:, :3] = np.round(rgb * 255.0)
    rec["rgba"][:, 3] = np.round(np.clip(g.opacities_N, 0.0, 1.0) * 255.0)
    rec["rot"] = np.clip(np.round(normalize_quats(g.quats_N4) * 128.0 + 128.0), 0, 255)
    path = Path(path)
    with atomic_path(path) as tmp:
        rec.tofile(tmp)
    return path
