"""A plain, slow float64 numpy rasterizer with the semantics of :func:`stages.raster.render`.

Written for reading and for tests, not for speed (small scenes, a few thousand pixels): every step is
the textbook formula, shares no code with the fast paths (rotation from :mod:`stages.geometry`, the SH
basis from scipy's complex spherical harmonics) and loops over Gaussians in depth order, updating all
pixels at once.
"""
from __future__ import annotations

import numpy as np

TILE, NEAR, LOW_PASS = 16, 0.01, 0.3


def real_sh_basis(dirs_N3: np.ndarray, degree: int) -> np.ndarray:
    """(N, (degree+1)^2) real SH of unit directions, in the 3DGS order and signs, from scipy.

    Y_lm = sqrt(2) Im Y_l^|m| (m < 0), Y_l0 (m = 0), sqrt(2) Re Y_l^m (m > 0), with scipy's complex
    Y_l^m (Condon-Shortley phase included); this is the basis of INRIA's ``computeColorFromSH``.
    """
    from scipy.special import sph_harm_y

    d = np.asarray(dirs_N3, np.float64)
    polar = np.arccos(np.clip(d[:, 2], -1.0, 1.0))
    azimuth = np.arctan2(d[:, 1], d[:, 0])
    cols = []
    for l in range(degree + 1):
        for m in range(-l, l + 1):
            y = sph_harm_y(l, abs(m), polar, azimuth)
            cols.append(np.sqrt(2) * y.imag if m < 0 else (y.real if m == 0 else np.sqrt(2) * y.real))
    return np.stack(cols, axis=1)


def sh_colors(g, campos_3: np.ndarray) -> np.ndarray:
    """(N, 3) max(SH(dir) + 0.5, 0), dir = normalize(mean - camera centre)."""
    d = g.means_N3.astype(np.float64) - campos_3
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    basis = real_sh_basis(d, g.sh_degree)  # (N, K)
    return np.maximum(np.einsum("nk,nkc->nc", basis, g.sh_NK3.astype(np.float64)) + 0.5, 0.0)


def project_reference(g, K_33, R_33, t_3, width, height):
    """Per Gaussian: mean2d (N, 2), cov2d (N, 2, 2) incl. low-pass, z (N,), tile rect (N, 4), kept (N,)."""
    from ..geometry import rotmat_from_wxyz

    fx, fy, cx, cy = K_33[0, 0], K_33[1, 1], K_33[0, 2], K_33[1, 2]
    p = g.means_N3.astype(np.float64) @ R_33.T + t_3  # (N, 3)
    z = p[:, 2]
    zs = np.where(z > NEAR, z, 1.0)
    Rg = rotmat_from_wxyz(g.quats_N4)  # (N, 3, 3)
    M = Rg * g.scales_N3.astype(np.float64)[:, None, :]
    cov3 = M @ np.transpose(M, (0, 2, 1))  # (N, 3, 3)
    tan_x, tan_y = width / (2 * fx), height / (2 * fy)
    tx = zs * np.clip(p[:, 0] / zs, -(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x)
    ty = zs * np.clip(p[:, 1] / zs, -(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y)
    J = np.zeros((len(z), 2, 3))
    J[:, 0, 0], J[:, 0, 2] = fx / zs, -fx * tx / zs**2
    J[:, 1, 1], J[:, 1, 2] = fy / zs, -fy * ty / zs**2
    T = J @ R_33  # (N, 2, 3)
    cov2 = T @ cov3 @ np.transpose(T, (0, 2, 1)) + LOW_PASS * np.eye(2)
    mean2 = np.stack([fx * p[:, 0] / zs + cx, fy * p[:, 1] / zs + cy], axis=1)
    det = np.linalg.det(cov2)
    mid = 0.5 * (cov2[:, 0, 0] + cov2[:, 1, 1])
    radius = np.ceil(3.0 * np.sqrt(mid + np.sqrt(np.maximum(0.1, mid**2 - det))))
    gx, gy = -(-width // TILE), -(-height // TILE)
    q = mean2 - 0.5  # INRIA's rect works on the pixel-index position
    rect = np.stack([np.clip(np.trunc((q[:, 0] - radius) / TILE), 0, gx),
                     np.clip(np.trunc((q[:, 1] - radius) / TILE), 0, gy),
                     np.clip(np.trunc((q[:, 0] + radius + TILE - 1) / TILE), 0, gx),
                     np.clip(np.trunc((q[:, 1] + radius + TILE - 1) / TILE), 0, gy)], axis=1).astype(int)
    kept = (z > NEAR) & (det > 0) & (rect[:, 2] > rect[:, 0]) & (rect[:, 3] > rect[:, 1])
    return mean2, cov2, z, rect, kept


def render_reference(g, K_33, R_33, t_3, width: int, height: int, background=(0.0, 0.0, 0.0)):
    """(rgb (H, W, 3), alpha (H, W), accumulated depth (H, W)) float64, one Gaussian at a time."""
    R_33, t_3 = np.asarray(R_33, np.float64), np.asarray(t_3, np.float64)
    mean2, cov2, z, rect, kept = project_reference(g, K_33, R_33, t_3, width, height)
    colors = sh_colors(g, -R_33.T @ t_3)
    jj, ii = np.mgrid[0:height, 0:width]
    pix = np.stack([ii.ravel() + 0.5, jj.ravel() + 0.5], axis=1)  # (P, 2) pixel centres
    tile_x, tile_y = ii.ravel() // TILE, jj.ravel() // TILE
    T = np.ones(len(pix))
    done = np.zeros(len(pix), bool)
    C, D = np.zeros((len(pix), 3)), np.zeros(len(pix))
    for n in np.flatnonzero(kept)[np.argsort(z[kept], kind="stable")]:
        in_tiles = (tile_x >= rect[n, 0]) & (tile_x < rect[n, 2]) & (tile_y >= rect[n, 1]) & (tile_y < rect[n, 3])
        d = pix - mean2[n]
        power = -0.5 * np.einsum("pi,ij,pj->p", d, np.linalg.inv(cov2[n]), d)
        alpha = np.minimum(0.99, g.opacities_N[n] * np.exp(power))
        use = in_tiles & ~done & (power <= 0) & (alpha >= 1 / 255)
        t_next = T * (1 - alpha)
        stop = use & (t_next < 1e-4)
        done |= stop
        use &= ~stop
        w = np.where(use, alpha * T, 0.0)
        C += w[:, None] * colors[n]
        D += w * z[n]
        T = np.where(use, t_next, T)
    rgb = C + T[:, None] * np.asarray(background, np.float64)
    return rgb.reshape(height, width, 3), (1 - T).reshape(height, width), D.reshape(height, width)
