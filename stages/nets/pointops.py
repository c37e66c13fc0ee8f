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


def voxel_counts(points_N3: np.ndarray, voxel: float) -> np.ndarray:
    """How many points each occupied voxel of size ``voxel`` holds."""
    return np.unique(_voxel_keys(points_N3, voxel), return_counts=True)[1]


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
                     s_lengths_B: np.ndarray, radius: float | np.ndarray, max_neighbors: int) -> np.ndarray:
    """(M, H) indices of up to ``max_neighbors`` nearest supports within ``radius`` (closest first), per cloud.

    ``radius`` is one for all queries or one per query (M,). Missing neighbours are the shadow index
    ``len(supports_N3)``.
    """
    per_query = np.ndim(radius) > 0
    shadow = len(supports_N3)
    out = np.full((len(queries_M3), max_neighbors), shadow, np.int64)
    for (qa, qb), (sa, sb) in zip(_splits(q_lengths_B), _splits(s_lengths_B)):
        if qb == qa or sb == sa:
            continue
        tree = cKDTree(supports_N3[sa:sb])
        k = min(max_neighbors, sb - sa)
        bound = float(np.max(radius[qa:qb])) if per_query else radius
        dist, idx = tree.query(queries_M3[qa:qb], k=k, distance_upper_bound=bound, workers=-1)
        dist, idx = dist.reshape(qb - qa, k), idx.reshape(qb - qa, k)
        valid = np.isfinite(dist)
        if per_query:
            valid &= dist <= np.asarray(radius[qa:qb])[:, None]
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
    # the adaptive layout (build_adaptive_pyramid): each point's own KPConv radius per stage, and the radius of
    # each stage-(s+1) point's pooling neighbourhood in stage s; voxels and radii then hold their medians
    point_radii: list[np.ndarray] | None = None
    pool_radii: list[np.ndarray] | None = None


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


def octree_cells(points_N3: np.ndarray, levels: int = 14) -> tuple[float, np.ndarray, np.ndarray]:
    """The octree of the cloud's bounding cube, every level at once: (the cube's edge, each point's cell at each
    level (N, levels + 1) as a rank among that level's occupied cells, and that cell's point count (N, levels + 1)).

    Level l's cells are the voxels of the uniform grid of size edge / 2^l (the same origin), so they nest."""
    p = points_N3.astype(np.float64) - points_N3.min(0)
    edge = float(np.max(p.max(0))) * (1 + 1e-6) or 1.0
    cells, counts = [], []
    for level in range(levels + 1):
        _, inv, cnt = np.unique(_voxel_keys(p, edge / 2 ** level), return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        cells.append(inv)
        counts.append(cnt[inv])
    return edge, np.stack(cells, 1), np.stack(counts, 1)


def octree_leaves(points_N3: np.ndarray, cap: float, levels: int = 14,
                  cells: tuple[float, np.ndarray, np.ndarray] | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split the cloud's bounding cube into octants until each holds at most ``cap`` points (or ``levels``
    halvings are done): (barycentres (M, 3) float32, edge length of each leaf (M,), each point's leaf (N,)).

    A point's leaf is its cell at the first level where that cell holds at most ``cap`` points (its parents all
    held more, so were split). ``cells``: ``octree_cells(points_N3, levels)``, computed once for several caps.
    """
    edge, cell, count = cells if cells is not None else octree_cells(points_N3, levels)
    n, last = len(points_N3), cell.shape[1] - 1
    small = count <= cap
    small[:, last] = True
    level = small.argmax(1)
    keys, leaf_of, members = np.unique(level * (n + 1) + cell[np.arange(n), level], return_inverse=True,
                                       return_counts=True)
    leaf_of = leaf_of.reshape(-1)
    p = points_N3.astype(np.float64)
    sums = np.stack([np.bincount(leaf_of, weights=p[:, d], minlength=len(keys)) for d in range(3)], 1)
    return ((sums / members[:, None]).astype(np.float32), (edge / 2.0 ** (keys // (n + 1))).astype(np.float32),
            leaf_of)


def leaves_for_count(points_N3: np.ndarray, target: int, iters: int = 20, tol: float = 0.01,
                     cells: tuple[float, np.ndarray, np.ndarray] | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The octree leaves (octree_leaves) whose number is about ``target`` (within ``tol`` of it, or the nearest
    of ``iters`` tries): bisection on the cap (log scale), on one octree (``cells``, else built here)."""
    cells = cells if cells is not None else octree_cells(points_N3)
    lo, hi = 0.0, float(np.log(max(len(points_N3), 2)))
    best = None
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        out = octree_leaves(points_N3, float(np.exp(mid)), cells=cells)
        if best is None or abs(len(out[0]) - target) < abs(len(best[0]) - target):
            best = out
        if abs(len(out[0]) - target) <= tol * target:
            break
        if len(out[0]) > target:
            lo = mid
        else:
            hi = mid
    return best


def build_adaptive_pyramid(points_N3: np.ndarray, num_stages: int, final_count: int, conv_radius: float,
                           max_neighbors: list[int], ratio: int = 4) -> Pyramid:
    """A pyramid of one cloud whose points follow the density of the input (octree leaves of about equal
    point counts: ``final_count`` last-stage points, ``ratio`` times more at each stage before) instead of
    filling space evenly, each with its own KPConv radius: ``conv_radius`` times its leaf's edge (a stage-0
    point: half the edge of its stage-1 leaf, as the uniform pyramid's stage-0 voxel is half of stage 1's).

    A uniform grid spends its points on space: on an object before a large backdrop most points land on the
    backdrop (EXPERIMENTS.md, H-AL).
    Here a region gets points in proportion to its Gaussians; a point's neighbourhood scales with its leaf.
    A stage-(s+1) point pools stage s within half its own radius (the uniform pyramid's radius of stage s).
    """
    pts = [points_N3.astype(np.float32)]
    sizes: list[np.ndarray] = [None]  # filled below for stage 0
    leaf_of_first, cells = None, octree_cells(points_N3)  # one octree: each stage is a cut through it
    for s in range(1, num_stages):
        c, e, leaf_of = leaves_for_count(points_N3, final_count * ratio ** (num_stages - 1 - s), cells=cells)
        pts.append(c)
        sizes.append(e)
        if s == 1:
            leaf_of_first = leaf_of
    sizes[0] = sizes[1][leaf_of_first] / 2 if num_stages > 1 else np.full(len(points_N3), 1.0, np.float32)
    radii = [(conv_radius * e).astype(np.float32) for e in sizes]
    lens = [np.array([len(p)], np.int64) for p in pts]
    neighbors = [radius_neighbors(pts[s], lens[s], pts[s], lens[s], radii[s], max_neighbors[s])
                 for s in range(num_stages)]
    pool_r = [radii[s + 1] / 2 for s in range(num_stages - 1)]
    pools = [radius_neighbors(pts[s + 1], lens[s + 1], pts[s], lens[s], pool_r[s], max_neighbors[s])
             for s in range(num_stages - 1)]
    return Pyramid(pts, lens, neighbors, pools, [float(np.median(e)) for e in sizes],
                   [float(np.median(r)) for r in radii], radii, pool_r)
