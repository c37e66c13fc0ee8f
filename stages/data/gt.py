"""Ground-truth 3D-2D matches for training (paper 3.3), occlusion-aware.

The encoder's points Q are projected with the ground-truth pose through the view's full camera model
(distortion included, as PnP sees it), then mapped into the network image by ``net_from_img``: the 2 x 3
affine map from original-image pixels to network pixels (the plain resize (W_net / W, H_net / H) by default;
a crop, zoom or rotation of the training augmentation otherwise). A point is a positive when it is in front of
the camera, inside the original and the network image, and its camera z agrees with the z-depth rendered from
the full 3DGS at that pose within max(rel_tol * depth, abs_tol) (points behind a surface are hidden). The depth
maps are pinhole renders (distorted models render their pinhole part), so the depth is looked up at the pinhole
projection. M_gt(i, j) = 1 when Q_j falls in the 8 x 8 coarse cell i: a point matches at most one cell, a cell
many points.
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


def depth_agrees(Xc_N3: np.ndarray, camera, depth_HW: np.ndarray, rel_tol: float, abs_tol: float = 0.0) -> np.ndarray:
    """(N,) bool: whether each point (camera coordinates, in front and inside the image) lies on the surface a
    pinhole z-depth render of the camera shows at its pinhole projection, within max(rel_tol * depth, abs_tol);
    False where the render shows nothing (depth 0)."""
    ij = render_pixels(Xc_N3, camera, depth_HW.shape)
    return depth_close(Xc_N3[:, 2], depth_HW[ij[:, 1], ij[:, 0]], rel_tol, abs_tol)


def render_pixels(Xc_N3: np.ndarray, camera, shape_HW: tuple[int, int]) -> np.ndarray:
    """(N, 2) int64 (x, y): the pixel of a pinhole render of ``camera`` (H, W = ``shape_HW``) that shows each point
    (camera coordinates, in front), clipped to the image: where :func:`depth_agrees` reads the render."""
    K = np.asarray(camera.calibration_matrix(), np.float64)
    pin = (Xc_N3 @ K.T)[:, :2] / Xc_N3[:, 2:3]
    return np.clip(np.floor(pin).astype(np.int64), 0, [shape_HW[1] - 1, shape_HW[0] - 1])


def depth_close(z_N: np.ndarray, depth_N: np.ndarray, rel_tol: float, abs_tol: float = 0.0) -> np.ndarray:
    """(N,) bool: points at camera depth ``z`` lie on the rendered depths ``depth`` (read at their pixels) within
    max(rel_tol * depth, abs_tol); False where the render shows nothing (depth 0)."""
    d = np.asarray(depth_N).astype(np.float64)
    return (d > 0) & (np.abs(z_N - d) <= np.maximum(rel_tol * d, abs_tol))


def resize_affine(orig_wh: tuple[int, int], net_wh: tuple[int, int]) -> np.ndarray:
    """The 2 x 3 map original pixels -> network pixels of a plain resize (edges at integers in both)."""
    (W, H), (Wn, Hn) = orig_wh, net_wh
    return np.array([[Wn / W, 0.0, 0.0], [0.0, Hn / H, 0.0]])


def gt_matches(points_S3: np.ndarray, cam_from_world_34: np.ndarray, camera, net_wh: tuple[int, int],
               depth_HW: np.ndarray, rel_tol: float = 0.05, abs_tol: float = 0.0, stride: int = 8,
               net_from_img: np.ndarray | None = None) -> GTMatches:
    from ..geometry.cameras import project

    W, H = int(camera.width), int(camera.height)
    Wn, Hn = net_wh
    A = resize_affine((W, H), net_wh) if net_from_img is None else np.asarray(net_from_img, np.float64)
    R, t = cam_from_world_34[:, :3], cam_from_world_34[:, 3]
    Xc = points_S3.astype(np.float64) @ R.T + t  # (S, 3)
    z = Xc[:, 2]
    front = z > 1e-2
    uv, _ = project(camera, cam_from_world_34, points_S3)  # original pixels through the full model
    uv[~front] = -1.0
    xy_all = uv @ A[:, :2].T + A[:, 2]
    inside = front & np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    inside &= (xy_all[:, 0] >= 0) & (xy_all[:, 0] < Wn) & (xy_all[:, 1] >= 0) & (xy_all[:, 1] < Hn)
    visible = np.zeros(len(z), bool)
    visible[np.flatnonzero(inside)] = depth_agrees(Xc[inside], camera, depth_HW, rel_tol, abs_tol)
    j = np.flatnonzero(visible)
    xy = xy_all[j]
    wc = Wn // stride
    cells = np.floor(xy / stride).astype(np.int64)
    cells = np.minimum(cells, [wc - 1, Hn // stride - 1])
    return GTMatches(cells[:, 1] * wc + cells[:, 0], j, xy.astype(np.float32), int(inside.sum()))
