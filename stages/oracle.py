"""Oracle matches: 3D-2D correspondences made from the ground-truth pose, for checking everything after
``match`` (pnp, refine, evaluate) without a trained network. They are labelled as such in the artifact
(``config.oracle = true``) and by every command that uses them.

Scene Gaussians are projected with the true pose; those hidden behind a surface (camera z more than 5%
beyond the z-depth rendered at that pose) are dropped; ``noise_px`` Gaussian pixel noise and an
``outlier_fraction`` of random image positions are added so that RANSAC has something to do. The noise of
each query is drawn from a generator seeded by (seed, query name), not from one shared stream: a resumed run
skips the queries it holds and must still draw, for the others, what an unbroken run draws.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np


def query_rng(seed: int, name: str) -> np.random.Generator:
    """A generator that depends only on the seed and the query's name (not on which queries ran before)."""
    return np.random.default_rng([seed, int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "little")])


def oracle_matches(scene_h5: str | Path, queries: dict, gt: dict, output: str | Path, max_matches: int = 2000,
                   noise_px: float = 0.5, outlier_fraction: float = 0.2, seed: int = 0,
                   overwrite: bool = False) -> Path:
    from .artifacts import BatchWriter
    from .geometry import camera_to_text
    from .prep_gs import load_scene
    from .raster import render

    g, meta = load_scene(scene_h5)
    cfg = {"oracle": True, "max_matches": max_matches, "noise_px": noise_px, "outlier_fraction": outlier_fraction,
           "seed": seed}
    with BatchWriter(output, "matches", config=cfg, inputs={"scene": {"scene_id": meta["scene_id"]}},
                     scene_id=meta["scene_id"], model_id="oracle", overwrite=overwrite) as w:
        for name in sorted(queries):
            if name in w.done:
                continue
            cam, M = queries[name], np.asarray(gt[name], np.float64)[:3]
            rng = query_rng(seed, name)
            depth = render(g, cam, M).depth_HW
            Xc = g.means_N3.astype(np.float64) @ M[:, :3].T + M[:, 3]
            front = Xc[:, 2] > 0.05
            uv = np.full((len(Xc), 2), -1.0)
            uv[front] = cam.img_from_cam(Xc[front])
            inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
            idx = np.flatnonzero(inside)
            d = depth[np.floor(uv[idx, 1]).astype(int), np.floor(uv[idx, 0]).astype(int)]
            idx = idx[(d > 0) & (Xc[idx, 2] <= 1.05 * d)]
            idx = rng.choice(idx, min(max_matches, len(idx)), replace=False) if len(idx) else idx
            kp = np.clip(uv[idx] + rng.normal(0, noise_px, (len(idx), 2)), 0, [cam.width, cam.height])  # inside
            n_out = int(outlier_fraction * len(idx))
            kp[:n_out] = rng.uniform([0, 0], [cam.width, cam.height], (n_out, 2))
            w.add(name, {"keypoints": kp.astype(np.float32), "points3D": g.means_N3[idx].astype(np.float32),
                         "scores": np.ones(len(idx), np.float32), "point_ids": idx.astype(np.int64)},
                  {"camera": camera_to_text(cam), "oracle": True})
    return Path(output)
