"""Training losses (paper 3.3, after LoFTR)."""
from __future__ import annotations

import torch


def coarse_loss(log_conf_BLS: torch.Tensor, b: torch.Tensor, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
    """L_c = -mean log S(i, j) over the ground-truth pairs (0 when there are none); takes log S."""
    if len(b) == 0:
        return log_conf_BLS.sum() * 0.0
    return -log_conf_BLS[b, i, j].mean()


def fine_loss(xy_M2: torch.Tensor, var_M: torch.Tensor, target_M2: torch.Tensor) -> torch.Tensor:
    """L_f = mean of ||x~ - x||_2 / sigma^2 over the fine matches, with 1/sigma^2 detached and divided by its
    mean (LoFTR's normalisation, so that the loss scale does not depend on how peaked the heatmaps are)."""
    if len(xy_M2) == 0:
        return xy_M2.sum() * 0.0
    w = 1.0 / var_M.detach().clamp(min=1e-4)
    w = w / w.mean()
    return (w * torch.linalg.norm(xy_M2 - target_M2, dim=-1)).mean()
