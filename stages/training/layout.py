"""The point layout of a new cpu-recipe run that is not told one (``--set point_layout=grid|adaptive`` is).

A uniform grid spends its points on space; where the Gaussians crowd into a small part of it (an orbit around
one object, with a backdrop and a ground disk around it) almost none of the last stage's points lie on what the
views show, and the coarse level does not start (EXPERIMENTS.md, H-AL). In a room the two layouts place the
points alike and the grid, with the shipped start, was ahead (H-AL on a room).

So the run measures, for each training scene as the encoder gets it (opacity-filtered, subsampled to the
model's N_G Gaussians), the share of a uniform grid's occupied cells (sized for the model's ``num_points``)
that hold half of the Gaussians: 0.4-0.7 % on the synthetic orbit objects, 26-29 % on the synthetic rooms,
12.9 % on the real captured guitar (which gets the grid; neither layout was measured on a real capture). Under
``CONCENTRATED`` in every training scene the run takes the adaptive layout; else the grid (a mixed set of scenes
keeps the preset's grid, the layout the cross-scene runs used). The adaptive layout so taken comes with
``ADAPTIVE_POINTS`` scene points instead of the preset's ``num_points``."""
from __future__ import annotations

import numpy as np

CONCENTRATED = 0.05  # share of occupied grid cells holding half the Gaussians, under which a scene is "concentrated"


# the scene points of a run that takes the adaptive layout by this measurement (the cpu preset's 2,048 otherwise;
# fewer crowd each coarse cell less: EXPERIMENTS.md, H-N)
ADAPTIVE_POINTS = 1024


def grid_concentration(means_N3: np.ndarray, num_points: int) -> float:
    """The fraction of the occupied cells of a uniform grid with about ``num_points`` cells that together hold
    half of the points (the fullest cells first): 0.5 when the points are spread evenly, near 0 when they crowd."""
    from ..nets.pointops import voxel_counts, voxel_for_count

    p = np.asarray(means_N3, np.float64)
    if len(p) == 0:
        return 0.5  # nothing to place (the run itself says so): as spread as can be
    counts = voxel_counts(p, voxel_for_count(p, num_points))
    full_first = np.sort(counts)[::-1]
    cells = int(np.searchsorted(np.cumsum(full_first), len(p) / 2)) + 1
    return cells / len(counts)


def encoder_means(g, mcfg, seed: int = 0) -> np.ndarray:
    """The means the encoder is given of a loaded scene: training's opacity filter, then prepare_scene's seeded
    subsample."""
    from ..nets.model import subsample_rows
    from .data import encoder_rows

    m = g.means_N3[encoder_rows(g, mcfg.min_opacity)]
    rows = subsample_rows(len(m), mcfg.num_gaussians, seed)
    return m if rows is None else m[rows]


def choose_layout(shares: list[float]) -> str:
    """adaptive when every training scene is concentrated, else grid."""
    return "adaptive" if shares and max(shares) < CONCENTRATED else "grid"


def scene_layout(scene_dirs, mcfg) -> tuple[str, list[float]]:
    """(layout, grid concentrations) of the training scenes for the model config ``mcfg``. The scenes are measured
    in turn up to the first that is not concentrated (the answer is then the grid whatever follows), so a large
    set of rooms costs one scene's load."""
    from ..data.scenes import load_scene_data
    from ..gaussians import load_gaussians

    shares: list[float] = []
    for s in scene_dirs:
        shares.append(grid_concentration(encoder_means(load_gaussians(load_scene_data(s).ply), mcfg),
                                         mcfg.num_points))
        if shares[-1] >= CONCENTRATED:
            break
    return choose_layout(shares), shares
