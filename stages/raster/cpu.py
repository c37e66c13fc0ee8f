"""The CPU backend: numba projection, depth sort, tile binning and per-tile compositing.

Steps and what each adds (N Gaussians, I tile-Gaussian pairs, T tiles of 16x16 px):

1. :func:`kernels.project` (parallel over N): 2D mean, conic, camera z, SH colour, touched tiles.
2. :func:`kernels.argsort_positive` (a stable radix sort) of the kept Gaussians' depth, then
   :func:`kernels.bin_tiles`: per-tile id lists in depth order (offsets (T+1,), ids (I,)).
3. :func:`kernels.composite` (parallel over T): colour, alpha and accumulated depth per pixel.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernels

NEAR = 0.01


@dataclass
class Projected:
    """Per-Gaussian screen-space data (see :func:`kernels.project`) and the tile lists."""

    xy_N2: np.ndarray
    conic_N3: np.ndarray
    depth_N: np.ndarray
    rgb_N3: np.ndarray
    opac_N: np.ndarray
    rect_N4: np.ndarray
    offsets_T: np.ndarray  # (T+1,) i64 start of each tile's list in ids_I
    ids_I: np.ndarray      # (I,) i32 Gaussian index, depth order within each tile
    tiles_x: int
    tiles_y: int


def _f32(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32)


def project_and_bin(g, K_33: np.ndarray, Rcw_33: np.ndarray, tcw_3: np.ndarray, width: int, height: int) -> Projected:
    """Steps 1 and 2: screen-space Gaussians and per-tile depth-ordered lists."""
    n = len(g)
    xy, conic = np.zeros((n, 2), np.float32), np.zeros((n, 3), np.float32)
    depth, rgb = np.zeros(n, np.float32), np.zeros((n, 3), np.float32)
    rect = np.zeros((n, 4), np.int32)
    opac = _f32(g.opacities_N)
    if n:
        kernels.project(_f32(g.means_N3), _f32(g.quats_N4), _f32(g.scales_N3), opac, _f32(g.sh_NK3),
                        np.ascontiguousarray(Rcw_33, np.float64), np.ascontiguousarray(tcw_3, np.float64),
                        float(K_33[0, 0]), float(K_33[1, 1]), float(K_33[0, 2]), float(K_33[1, 2]),
                        int(width), int(height), NEAR, xy, conic, depth, rgb, rect)
    tiles_x = (width + kernels.TILE - 1) // kernels.TILE
    tiles_y = (height + kernels.TILE - 1) // kernels.TILE
    kept = np.flatnonzero(rect[:, 2] > rect[:, 0])
    order = kept[kernels.argsort_positive(depth[kept])]  # depths are > near > 0
    offsets, ids = kernels.bin_tiles(order, rect[order], tiles_x, tiles_y)
    return Projected(xy, conic, depth, rgb, opac, rect, offsets, ids, tiles_x, tiles_y)


def render_cpu(g, K_33: np.ndarray, Rcw_33: np.ndarray, tcw_3: np.ndarray, width: int, height: int,
               background_3: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb (H, W, 3), alpha (H, W), accumulated depth (H, W)), all float32."""
    p = project_and_bin(g, K_33, Rcw_33, tcw_3, width, height)
    rgb = np.empty((height, width, 3), np.float32)
    alpha = np.empty((height, width), np.float32)
    depth_acc = np.empty((height, width), np.float32)
    kernels.composite(p.offsets_T, p.ids_I, p.xy_N2, p.conic_N3, p.opac_N, p.rgb_N3, p.depth_N, int(width),
                      int(height), p.tiles_x, _f32(background_3), rgb, alpha, depth_acc)
    return rgb, alpha, depth_acc


def depth_at_cpu(g, K_33: np.ndarray, Rcw_33: np.ndarray, tcw_3: np.ndarray, width: int, height: int,
                 pixels_M2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(alpha (M,), accumulated depth (M,)) float32 of :func:`render_cpu` at the integer pixels ``pixels_M2`` (x, y)
    only: the same projection and tile lists, composited at those pixels (:func:`kernels.composite_depth_at`)."""
    p = project_and_bin(g, K_33, Rcw_33, tcw_3, width, height)
    pix = np.ascontiguousarray(pixels_M2, np.int64).reshape(-1, 2)
    tile = (pix[:, 1] // kernels.TILE) * p.tiles_x + pix[:, 0] // kernels.TILE
    order = np.argsort(tile, kind="stable")
    qstart = np.searchsorted(tile[order], np.arange(p.tiles_x * p.tiles_y + 1))
    alpha, depth_acc = np.empty(len(pix), np.float32), np.empty(len(pix), np.float32)
    kernels.composite_depth_at(p.offsets_T, p.ids_I, p.xy_N2, p.conic_N3, p.opac_N, p.depth_N, int(width),
                               int(height), p.tiles_x, qstart, np.ascontiguousarray(pix[order]), alpha, depth_acc)
    out_a, out_d = np.empty_like(alpha), np.empty_like(depth_acc)
    out_a[order], out_d[order] = alpha, depth_acc
    return out_a, out_d
