"""The optional CUDA backend through gsplat (``pip install gsplat``, extra ``cuda``).

gsplat's "classic" mode matches the INRIA semantics used here (pixel centres at i + 0.5, 0.3 px
low-pass, 1/255 and 1e-4 thresholds, max(SH + 0.5, 0)) with two differences: it caps alpha at 0.999
(INRIA: 0.99), and it assigns tiles by the opacity-aware extent of alpha >= 1/255 per axis where INRIA
(and the CPU backend) use the 3-sigma circle, so it keeps the faint tails (alpha < 0.011) of opaque
Gaussians just past 3 sigma that INRIA's tiles may cut. The parity test allows for both.
"""
from __future__ import annotations

import numpy as np


def render_gsplat(g, K_33: np.ndarray, Rcw_33: np.ndarray, tcw_3: np.ndarray, width: int, height: int,
                  background_3: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb (H, W, 3), alpha (H, W), accumulated depth (H, W)) float32 numpy, rendered on CUDA."""
    import torch
    from gsplat import rasterization

    dev = torch.device("cuda")

    def cu(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(a, np.float32), device=dev)

    view = np.eye(4)
    view[:3, :3], view[:3, 3] = Rcw_33, tcw_3
    with torch.no_grad():
        colors, alphas, _ = rasterization(
            means=cu(g.means_N3), quats=cu(g.quats_N4), scales=cu(g.scales_N3), opacities=cu(g.opacities_N),
            colors=cu(g.sh_NK3), viewmats=cu(view)[None], Ks=cu(K_33)[None], width=int(width),
            height=int(height), near_plane=0.01, eps2d=0.3, sh_degree=g.sh_degree, packed=False,
            tile_size=16, backgrounds=cu(background_3)[None], render_mode="RGB+D", rasterize_mode="classic")
    out = colors[0].float().cpu().numpy()  # (H, W, 4): r, g, b, sum(w z)
    return (np.ascontiguousarray(out[..., :3]), np.ascontiguousarray(alphas[0, ..., 0].float().cpu().numpy()),
            np.ascontiguousarray(out[..., 3]))
