"""Ground-truth 3D-2D matches for training (paper 3.3), occlusion-aware.

The encoder's points Q are projected with the ground-truth pose into the network image (intrinsics scaled by
(W_net / W, H_net / H)); a point is a positive when it is in front of the camera, inside the image, and its
camera z agrees with the z-depth rendered from the full 3DGS at that pose within
max(rel_tol * depth, abs_tol) (points behind a surface are hidden). M_gt(i, j) = 1 when Q_j falls in the
8 x 8 coarse cell i: a point matches at most one cell, a cell many points.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class GTMatches:
    i_ids: np.ndarray   # (G,) coarse cell index, row-major over (H/8, W/8)
    j_ids: np.ndarray   # (G,) scene point index
    xy: np.ndarray      # (G, 2) projected position in network-image pixels (edges at integers)
    num_in_view: int    # points in front and inside the image, before the occlusion test


def gt_matches(points_S3: np.ndarray, cam_from_world_34: np.ndarray, K_orig: np.ndarray, orig_wh: tuple[int, int],
               net_wh: tuple[int, int], depth_HW: np.ndarray, rel_tol: float = 0.05, abs_tol: float = 0.0,
               stride: int = 8) -> GTMatches:
    W, H = orig_wh
    Wn, Hn = net_wh
    R, t = cam_from_world_34[:, :3], cam_from_world_34[:, 3]
    Xc = points_S3.astype(np.float64) @ R.T + t  # (S, 3)
    z = Xc[:, 2]
    front = z > 1e-2
    uv = np.full((len(z), 2), -1.0)
    uv[front] = (Xc[front] @ K_orig.T)[:, :2] / z[front, None]  # original pixels, edges at integers
    inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    ij = np.floor(uv[inside]).astype(np.int64)
    d = depth_HW[ij[:, 1], ij[:, 0]].astype(np.float64)
    visible = np.zeros(len(z), bool)
    visible[np.flatnonzero(inside)] = (d > 0) & (np.abs(z[inside] - d) <= np.maximum(rel_tol * d, abs_tol))
    j = np.flatnonzero(visible)
    xy = uv[j] * np.array([Wn / W, Hn / H])
    wc = Wn // stride
    cells = np.floor(xy / stride).astype(np.int64)
    cells = np.minimum(cells, [wc - 1, Hn // stride - 1])
    return GTMatches(cells[:, 1] * wc + cells[:, 0], j, xy.astype(np.float32), int(inside.sum()))
