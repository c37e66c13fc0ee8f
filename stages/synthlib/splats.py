"""Surface samples -> Gaussians with the statistics of trained 3DGS scenes.

- flat: the smallest scale lies along the surface normal (2-8 % of the in-plane scales), the rotation
  maps local axes (t1, t2, n) to world, with a random in-plane angle and anisotropy;
- sized to the local sampling spacing ``d``: in-plane std ~ ``coverage * d`` times a log-normal spread, so
  neighbours overlap and surfaces render closed;
- opacity: a fixed share (default 85 %) >= 0.9, the other surface Gaussians lower, plus 1-3 % floaters
  of low opacity in free space;
- SH of degree ``sh_degree``: DC from the colour, small higher-order terms (a per-surface gloss plus noise)
  for mild view dependence.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..gaussians.model import SH_C0, Gaussians
from .shapes import Samples, rotmat_to_wxyz

SH_NOISE_BY_DEGREE = (0.0, 0.03, 0.015, 0.008)  # std of per-Gaussian higher-order coefficients


@dataclass
class SplatParts:
    """Unassembled Gaussians of one surface or of the floaters (opacity is assigned at assembly)."""

    means_N3: np.ndarray
    R_N33: np.ndarray
    scales_N3: np.ndarray
    rgb_N3: np.ndarray
    gloss: float  # amplitude of this surface's degree-1 view dependence
    floater: bool = False


def surface_splats(rng: np.random.Generator, s: Samples, rgb_N3: np.ndarray, d: float, gloss: float,
                   coverage: float = 0.85, spread: float = 0.3, flatness: float = 0.04) -> SplatParts:
    """Flat Gaussians on the samples ``s`` of a surface sampled at spacing ``d``."""
    n = len(s)
    nrm = s.normals_N3 / np.linalg.norm(s.normals_N3, axis=1, keepdims=True)
    t1 = s.tangents_N3 - (s.tangents_N3 * nrm).sum(1, keepdims=True) * nrm
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(nrm, t1)
    phi = rng.uniform(0, np.pi, n)[:, None]
    a1 = np.cos(phi) * t1 + np.sin(phi) * t2
    a2 = np.cross(nrm, a1)
    R = np.stack([a1, a2, nrm], axis=2)  # columns: local x, y, z(normal) in world
    size = coverage * d * np.exp(rng.normal(0.0, spread, n))
    aniso = np.exp(np.abs(rng.normal(0.0, 0.35, n)))
    s1, s2 = size * np.sqrt(aniso), size / np.sqrt(aniso)
    sn = np.minimum(s1, s2) * flatness * np.exp(rng.normal(0.0, 0.4, n))
    means = s.points_N3 + nrm * rng.normal(0.0, 1.0, (n, 1)) * sn[:, None] * 0.5
    rgb = np.clip(rgb_N3 + rng.normal(0.0, 0.012, (n, 3)), 0.0, 1.0)
    return SplatParts(means, R, np.stack([s1, s2, sn], 1), rgb, gloss)


def near_surface_points(rng, parts: list[SplatParts], n: int, lo: float, hi: float) -> np.ndarray:
    """``n`` points in front of random surface Gaussians, ``lo``-``hi`` along their normals (where a
    trained 3DGS scene has most of its floaters: just off the surfaces)."""
    surf = [p for p in parts if not p.floater]
    sizes = np.array([len(p.means_N3) for p in surf], float)
    which = rng.choice(len(surf), n, p=sizes / sizes.sum())
    out = np.empty((n, 3))
    for j in np.unique(which):
        sel = np.flatnonzero(which == j)
        rows = rng.integers(0, len(surf[j].means_N3), len(sel))
        normal = surf[j].R_N33[rows, :, 2]
        out[sel] = surf[j].means_N3[rows] + normal * rng.uniform(lo, hi, (len(sel), 1))
    return out


def floater_splats(rng: np.random.Generator, means_N3: np.ndarray, d: float, palette_N3: np.ndarray) -> SplatParts:
    """Faint, blurry, roughly isotropic Gaussians at ``means_N3`` (opacities are set in :func:`assemble`)."""
    n = len(means_N3)
    Q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    Q *= np.sign(np.linalg.det(Q))[:, None, None]
    scales = d * np.exp(rng.normal(0.0, 0.4, (n, 1)) + rng.normal(0.0, 0.25, (n, 3)))
    rgb = np.clip(palette_N3[rng.integers(0, len(palette_N3), n)] + rng.normal(0, 0.1, (n, 3)), 0, 1)
    return SplatParts(np.asarray(means_N3, float), Q, scales, rgb, 0.0, floater=True)


def assemble(rng: np.random.Generator, parts: list[SplatParts], sh_degree: int, opaque_fraction: float = 0.85
             ) -> Gaussians:
    """Concatenate parts, assign opacities (exactly ``round(opaque_fraction * N)`` >= 0.9) and SH."""
    means = np.concatenate([p.means_N3 for p in parts])
    R = np.concatenate([p.R_N33 for p in parts])
    scales = np.concatenate([p.scales_N3 for p in parts])
    rgb = np.concatenate([p.rgb_N3 for p in parts])
    floater = np.concatenate([np.full(len(p.means_N3), p.floater) for p in parts])
    gloss = np.concatenate([np.full(len(p.means_N3), p.gloss) for p in parts])
    n = len(means)

    opacity = np.empty(n)
    surf = np.flatnonzero(~floater)
    n_opaque = min(len(surf), int(round(opaque_fraction * n)))
    order = rng.permutation(surf)
    hi, lo = order[:n_opaque], order[n_opaque:]
    opacity[hi] = 0.9 + 0.095 * rng.beta(4.0, 1.3, len(hi))
    opacity[lo] = 0.08 + 0.8 * rng.beta(2.0, 1.2, len(lo))
    fl = np.flatnonzero(floater)
    opacity[fl] = 0.01 + 0.25 * rng.beta(1.0, 3.0, len(fl))

    k = (sh_degree + 1) ** 2
    sh = np.zeros((n, k, 3))
    sh[:, 0] = (rgb - 0.5) / SH_C0
    if sh_degree >= 1:
        # degree 1: a smooth "sheen" per surface (same direction and tint for its Gaussians) plus noise
        sheen = np.zeros((n, 3, 3))
        for g in np.unique(gloss):
            if g <= 0:
                continue
            sel = gloss == g
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            tint = 0.7 + 0.3 * rng.random(3)
            sheen[sel] = g * direction[:, None] * tint[None, :]
        sh[:, 1:4] = sheen + rng.normal(0.0, SH_NOISE_BY_DEGREE[1], (n, 3, 3))
    for deg in range(2, sh_degree + 1):
        sh[:, deg ** 2:(deg + 1) ** 2] = rng.normal(0.0, SH_NOISE_BY_DEGREE[deg], (n, 2 * deg + 1, 3))
    return Gaussians(
        means_N3=means.astype(np.float32),
        quats_N4=rotmat_to_wxyz(R).astype(np.float32),
        scales_N3=scales.astype(np.float32),
        opacities_N=opacity.astype(np.float32),
        sh_NK3=sh.astype(np.float32),
        normals_N3=np.zeros((n, 3), np.float32),
    )
