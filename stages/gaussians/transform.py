"""A similarity transform of a 3DGS scene (x -> s R x + t) and of the cameras that look at it, so that every
view renders the same image in the new frame: means and scales move and scale, rotations compose, and the
view-dependent colour (SH of degree 1-3) is rotated with R.

Used by training's frame augmentation (issue 14): a scene's world frame is arbitrary (COLMAP's first camera, a
dataparser's orientation), so a model that is to work on unseen scenes must not learn it.
"""
from __future__ import annotations

import numpy as np

from ..geometry.poses import rotmat_from_wxyz, wxyz_from_rotmat
from .model import SH_C0, SH_C1, SH_C2, SH_C3, Gaussians


def sh_basis(d_M3: np.ndarray) -> np.ndarray:
    """(M, 16) real SH basis of degrees 0-3 at unit directions, in the 3DGS order and signs (as the rasterizer
    evaluates colour, stages/raster/kernels.py)."""
    x, y, z = d_M3[:, 0], d_M3[:, 1], d_M3[:, 2]
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    return np.stack([
        np.full_like(x, SH_C0), -SH_C1 * y, SH_C1 * z, -SH_C1 * x,
        SH_C2[0] * xy, SH_C2[1] * yz, SH_C2[2] * (2 * zz - xx - yy), SH_C2[3] * xz, SH_C2[4] * (xx - yy),
        SH_C3[0] * y * (3 * xx - yy), SH_C3[1] * xy * z, SH_C3[2] * y * (4 * zz - xx - yy),
        SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy), SH_C3[4] * x * (4 * zz - xx - yy), SH_C3[5] * z * (xx - yy),
        SH_C3[6] * x * (xx - 3 * yy)], 1)


def sh_rotation(R_33: np.ndarray, degree: int = 3) -> np.ndarray:
    """(K, K) block-diagonal M with colour'(d) = colour(R^T d) for coefficients c' = M c, K = (degree + 1)^2.

    Each degree's block is the least-squares solution of Y_l(d) M_l = Y_l(R^T d) over many directions d, which
    is exact (a rotation maps each degree's space onto itself), whatever the basis' sign convention."""
    d = np.random.default_rng(0).normal(size=(128, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    Y, Yr = sh_basis(d), sh_basis(d @ np.asarray(R_33, np.float64))  # rows: Y(d), Y(R^T d)
    K = (degree + 1) ** 2
    M = np.zeros((K, K))
    for lo in (l * l for l in range(degree + 1)):
        hi = lo + 2 * int(round(np.sqrt(lo))) + 1
        M[lo:hi, lo:hi] = np.linalg.lstsq(Y[:, lo:hi], Yr[:, lo:hi], rcond=None)[0]
    return M


def quat_multiply(a_4: np.ndarray, b_N4: np.ndarray) -> np.ndarray:
    """a * b for one quaternion a and (N, 4) quaternions b, (w, x, y, z)."""
    w1, x1, y1, z1 = a_4
    w2, x2, y2, z2 = b_N4.T
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], 1)


def transform_gaussians(g: Gaussians, scale: float, R_33: np.ndarray, t_3: np.ndarray) -> Gaussians:
    """The scene in the frame x' = scale * R x + t (R a proper rotation, scale > 0)."""
    R = np.asarray(R_33, np.float64)
    if abs(np.linalg.det(R) - 1.0) > 1e-6 or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or scale <= 0:
        raise ValueError("transform_gaussians needs a proper rotation and a positive scale")
    q = quat_multiply(wxyz_from_rotmat(R), g.quats_N4.astype(np.float64))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    k = g.sh_NK3.shape[1]
    M = sh_rotation(R, int(round(np.sqrt(k))) - 1)
    sh = np.matmul(M.astype(np.float32), g.sh_NK3)  # (K, K) @ (N, K, 3)
    normals = None if g.normals_N3 is None else (g.normals_N3 @ R.T.astype(np.float32)).astype(np.float32)
    return Gaussians((scale * g.means_N3.astype(np.float64) @ R.T + t_3).astype(np.float32), q.astype(np.float32),
                     (g.scales_N3 * scale).astype(np.float32), g.opacities_N.copy(), sh.astype(np.float32), normals,
                     g.source_index_N.copy())


def transform_camera_pose(cam_from_world_34: np.ndarray, scale: float, R_33: np.ndarray,
                          t_3: np.ndarray) -> np.ndarray:
    """The pose in the new frame of a camera that sees the same image: (Rc R^T, scale tc - Rc R^T t). Its
    camera coordinates are ``scale`` times the old ones, so depths scale by ``scale``."""
    Rc, tc = cam_from_world_34[:, :3], cam_from_world_34[:, 3]
    Rn = Rc @ np.asarray(R_33, np.float64).T
    return np.c_[Rn, scale * tc - Rn @ np.asarray(t_3, np.float64)]


def colour_transform(g: Gaussians, gain: float, bias: float, saturation: float) -> Gaussians:
    """The scene with every rendered colour c (each view direction's) mapped to gain * S c + bias, S the
    saturation about the grey mean of the channels, S c = grey + saturation * (c - grey): what
    ``stages.training.data.apply_colour`` does to an image, so that a scene and its views can be recoloured
    together. Exact for the SH colour before the rasterizer's clamping: the map is affine in the colour and the
    colour is linear in the coefficients (DC carries the offset 0.5)."""
    S = saturation * np.eye(3) + (1.0 - saturation) / 3.0 * np.ones((3, 3))
    M = (gain * S).astype(np.float32)
    sh = g.sh_NK3 @ M.T  # (N, K, 3): every coefficient's colour through the linear part
    sh[:, 0] += np.float32((gain * 0.5 + bias - 0.5) / SH_C0)  # the offset: S keeps grey, so S 0.5 = 0.5
    return Gaussians(g.means_N3.copy(), g.quats_N4.copy(), g.scales_N3.copy(), g.opacities_N.copy(),
                     sh.astype(np.float32), None if g.normals_N3 is None else g.normals_N3.copy(),
                     g.source_index_N.copy())


def random_similarity(rng: np.random.Generator, max_log2_scale: float = 1.0) -> tuple[float, np.ndarray, np.ndarray]:
    """A uniformly random rotation, a log-uniform scale in [2^-m, 2^m] and no translation (the network sees
    coordinates relative to the scene's own centre)."""
    R = rotmat_from_wxyz(rng.normal(size=4))  # a normalized Gaussian 4-vector is a uniform rotation
    return float(2.0 ** rng.uniform(-max_log2_scale, max_log2_scale)), R, np.zeros(3)
