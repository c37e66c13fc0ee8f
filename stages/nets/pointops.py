"""Point-cloud operations for KPConv in stacked-batch form, in numpy/scipy (no compiled extension).

A batch of B clouds is stacked: ``points_N3`` holds every cloud's points one after the other and
``lengths_B`` says how many each has. Neighbour indices point into the stacked support points; a missing
neighbour is the *shadow* index ``len(supports)`` (KPConv pads features with a zero row there).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


def _splits(lengths_B: np.ndarray) -> list[tuple[int, int]]:
    ends = np.cumsum(lengths_B)
    return [(int(e - n), int(e)) for n, e in zip(lengths_B, ends)]


def _voxel_keys(p: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 key per point for its voxel (1-D keys make np.unique ~10x faster than rows)."""
    ijk = np.floor(p / voxel).astype(np.int64)
    ijk -= ijk.min(0)
    dims = ijk.max(0) + 1
    return (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]


def grid_subsample(points_N3: np.ndarray, lengths_B: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Barycentres of the occupied voxels of size ``voxel``, per cloud: (points_M3 float32, lengths_B)."""
    out, out_len = [], []
    for a, b in _splits(lengths_B):
        p = points_N3[a:b].astype(np.float64)
        if len(p) == 0:
            out_len.append(0)
            continue
        _, inverse, counts = np.unique(_voxel_keys(p, voxel), return_inverse=True, return_counts=True)
        sums = np.stack([np.bincount(inverse, weights=p[:, d], minlength=len(counts)) for d in range(3)], 1)
        out.append(sums / counts[:, None])
        out_len.append(len(counts))
    pts = np.concatenate(out).astype(np.float32) if out else np.zeros((0, 3), np.float32)
    return pts, np.asarray(out_len, np.int64)


def count_voxels(points_N3: np.ndarray, voxel: float) -> int:
    return len(np.unique(_voxel_keys(points_N3, voxel)))


def voxel_for_count(points_N3: np.ndarray, target: int, iters: int = 18) -> float:
    """The voxel size whose grid subsample of ``points_N3`` has about ``target`` points (bisection on log size).

    This is how the encoder stays unit-free: sizes follow the scene, not an assumption of metres.
    """
    p = points_N3.astype(np.float64)
    if target >= len(np.unique(p, axis=0)):
        target = len(p)
    extent = float(np.max(p.max(0) - p.min(0))) or 1.0
    lo, hi = np.log(extent * 1e-6), np.log(extent * 2.0)  # count(hi) ~ 1, count(lo) ~ all points
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if count_voxels(p, np.exp(mid)) > target:
            lo = mid
        else:
            hi = mid
    return float(np.exp(hi))


def radius_neighbors(queries_M3: np.ndarray, q_lengths_B: np.ndarray, supports_N3: np.ndarray,
                     s_lengths_B: np.ndarray, radius: float, max_neighbors: int) -> np.ndarray:
    """(M, H) indices of up to ``max_neighbors`` nearest supports within ``radius`` (closest first), per cloud.

    Missing neighbours are the shadow index ``len(supports_N3)``.
    """
    shadow = len(supports_N3)
    out = np.full((len(queries_M3), max_neighbors), shadow, np.int64)
    for (qa, qb), (sa, sb) in zip(_splits(q_lengths_B), _splits(s_lengths_B)):
        if qb == qa or sb == sa:
            continue
        tree = cKDTree(supports_N3[sa:sb])
        k = min(max_neighbors, sb - sa)
        dist, idx = tree.query(queries_M3[qa:qb], k=k, distance_upper_bound=radius, workers=-1)
        dist, idx = dist.reshape(qb - qa, k), idx.reshape(qb - qa, k)
        valid = np.isfinite(dist)
        out[qa:qb, :k] = np.where(valid, idx + sa, shadow)
    return out


@dataclass
class Pyramid:
    """The stacked-batch inputs of a KPConv encoder with S stages.

    points[s]    (N_s, 3) float32   points of stage s (stage 0: the input Gaussians)
    lengths[s]   (B,)     int64
    neighbors[s] (N_s, H_s) int64   stage-s points -> stage-s points within radius[s]
    pools[s]     (N_{s+1}, H_s)     stage-(s+1) points -> stage-s points within radius[s] (s < S-1)
    voxels[s], radii[s]             the grid size and KPConv radius of stage s (scene units)
    """

    points: list[np.ndarray]
    lengths: list[np.ndarray]
    neighbors: list[np.ndarray]
    pools: list[np.ndarray]
    voxels: list[float]
    radii: list[float]


def build_pyramid(points_N3: np.ndarray, lengths_B: np.ndarray, num_stages: int, final_voxel: float,
                  conv_radius: float, max_neighbors: list[int]) -> Pyramid:
    """Grid-subsample stage by stage (voxel doubling, ending at ``final_voxel``) and find neighbours.

    Stage s has voxel size final_voxel / 2^(S-1-s) and KPConv radius ``conv_radius`` * voxel.
    """
    voxels = [final_voxel / 2 ** (num_stages - 1 - s) for s in range(num_stages)]
    radii = [conv_radius * v for v in voxels]
    pts, lens = [points_N3.astype(np.float32)], [np.asarray(lengths_B, np.int64)]
    for s in range(1, num_stages):
        p, n = grid_subsample(pts[-1], lens[-1], voxels[s])
        pts.append(p)
        lens.append(n)
    neighbors = [radius_neighbors(pts[s], lens[s], pts[s], lens[s], radii[s], max_neighbors[s])
                 for s in range(num_stages)]
    pools = [radius_neighbors(pts[s + 1], lens[s + 1], pts[s], lens[s], radii[s], max_neighbors[s])
             for s in range(num_stages - 1)]
    return Pyramid(pts, lens, neighbors, pools, voxels, radii)
