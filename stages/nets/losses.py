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
    mean (LoFTR's normalisation, so that the loss scale does not depend on how peaked the heatmaps are).
    ``var_M``: total variance (M,), or per-axis (M, 2) which is summed."""
    if len(xy_M2) == 0:
        return xy_M2.sum() * 0.0
    if var_M.dim() == 2:
        var_M = var_M.sum(-1)
    w = 1.0 / var_M.detach().clamp(min=1e-4)
    w = w / w.mean()
    return (w * torch.linalg.norm(xy_M2 - target_M2, dim=-1)).mean()


def fine_heatmap_loss(logits_MK: torch.Tensor, origin_M2: torch.Tensor, target_M2: torch.Tensor,
                      window: int) -> torch.Tensor:
    """Cross-entropy of each fine heatmap (M, w*w logits over the window's fine pixels, row-major) with the
    bilinear split of its target over the four fine-pixel centres around it: the target distribution's
    expectation is the target itself, so a heatmap that learns it puts its expected position there.
    ``origin_M2``: the windows' first fine pixel's corner (centres at origin + 2k + 1, image pixels); targets
    outside the window's centres are clamped to its border."""
    if len(logits_MK) == 0:
        return logits_MK.sum() * 0.0
    u = ((target_M2 - origin_M2 - 1.0) / 2.0).clamp(0.0, window - 1.0)  # (M, 2) in fine pixels, x then y
    lo = u.floor().clamp(max=window - 2)
    f = u - lo  # (M, 2) in [0, 1]
    lo = lo.long()
    logp = torch.log_softmax(logits_MK, -1)
    loss = logits_MK.new_zeros(len(logits_MK))
    for dx in (0, 1):
        for dy in (0, 1):
            w = (f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
            k = (lo[:, 1] + dy) * window + lo[:, 0] + dx
            loss = loss - w * logp.gather(1, k[:, None])[:, 0]
    return loss.mean()


def neighbour_targets(xy_G2: torch.Tensor, i_G: torch.Tensor, coarse_wh: tuple[int, int], sigma: float,
                      stride: int = 8) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The soft coarse target of each ground-truth pair: its cell and the 8 around it (inside the grid), each
    weighted by exp(-d^2 / 2 sigma^2), d the distance from the projected point to the cell's centre, normalised
    to sum to 1 per pair. -> (pair index (P,), cell (P,), weight (P,)) over the P valid (pair, cell) entries."""
    wc, hc = coarse_wh
    cx, cy = i_G % wc, i_G // wc
    d = torch.tensor([-1, 0, 1], device=i_G.device)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    nx, ny = cx[:, None] + dx.reshape(1, 9), cy[:, None] + dy.reshape(1, 9)  # (G, 9)
    ok = (nx >= 0) & (nx < wc) & (ny >= 0) & (ny < hc)
    centre = torch.stack([nx, ny], -1).to(xy_G2.dtype) * stride + stride / 2  # (G, 9, 2)
    w = torch.exp(-((centre - xy_G2[:, None]) ** 2).sum(-1) / (2 * sigma ** 2)) * ok
    w = w / w.sum(1, keepdim=True)
    g = torch.arange(len(i_G), device=i_G.device)[:, None].expand(-1, 9)
    return g[ok], (ny * wc + nx)[ok], w[ok]


def soft_coarse_loss(log_conf_BLS: torch.Tensor, b: torch.Tensor, i: torch.Tensor, j: torch.Tensor,
                     xy: torch.Tensor, coarse_wh: tuple[int, int], sigma: float) -> torch.Tensor:
    """Neighbour-tolerant coarse loss: -mean over pairs of sum_i' t(i') log S(i', j), t the
    :func:`neighbour_targets` weights (a point near a cell edge is rewarded in both cells; one cell off costs
    less than a stranger)."""
    if len(b) == 0:
        return log_conf_BLS.sum() * 0.0
    g, cells, w = neighbour_targets(xy, i, coarse_wh, sigma)
    return -(w * log_conf_BLS[b[g], cells, j[g]]).sum() / len(b)


def dustbin_loss(log_bin_pts_BS: torch.Tensor, log_bin_cells_BL: torch.Tensor, b: torch.Tensor, i: torch.Tensor,
                 j: torch.Tensor) -> torch.Tensor:
    """Supervision of non-matches: -log P(dustbin) for every scene point seen in no cell of a view and every
    cell that shows no point, each averaged per view and the two means averaged."""
    B, S = log_bin_pts_BS.shape
    L = log_bin_cells_BL.shape[1]
    pts_pos = torch.zeros(B, S, dtype=torch.bool, device=b.device)
    cells_pos = torch.zeros(B, L, dtype=torch.bool, device=b.device)
    pts_pos[b, j] = True
    cells_pos[b, i] = True
    terms = []
    for lp, pos in ((log_bin_pts_BS, pts_pos), (log_bin_cells_BL, cells_pos)):
        neg = ~pos
        if neg.any():
            terms.append(-(lp * neg).sum() / neg.sum())
    return sum(terms) / len(terms) if terms else log_bin_pts_BS.sum() * 0.0
