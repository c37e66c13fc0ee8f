"""Random Gaussians with the statistics of trained 3DGS files, for tests and benchmarks."""
from __future__ import annotations

import numpy as np

from .model import Gaussians, normalize_quats, sigmoid


def random_gaussians(n: int, sh_degree: int = 3, seed: int = 0, extent: float = 2.0) -> Gaussians:
    """``n`` Gaussians in a cube of side ``extent``: log-normal scales, opacities spread over (0, 1)
    (about half above 0.5), random rotations and SH coefficients of every degree up to ``sh_degree``."""
    rng = np.random.default_rng(seed)
    k = (sh_degree + 1) ** 2
    sh = np.empty((n, k, 3), np.float32)
    sh[:, 0] = rng.normal(0.0, 1.0, (n, 3))
    if k > 1:
        sh[:, 1:] = rng.normal(0.0, 0.1, (n, k - 1, 3))
    return Gaussians(
        means_N3=rng.uniform(-extent / 2, extent / 2, (n, 3)).astype(np.float32),
        quats_N4=normalize_quats(rng.normal(size=(n, 4)).astype(np.float32)),
        scales_N3=np.exp(rng.normal(np.log(0.01 * extent), 0.7, (n, 3))).astype(np.float32),
        opacities_N=sigmoid(rng.normal(0.5, 2.5, n).astype(np.float32)),
        sh_NK3=sh,
        normals_N3=np.zeros((n, 3), np.float32),
    )
