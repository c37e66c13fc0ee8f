"""Coarse matching (dual-softmax + mutual nearest neighbours) and fine matching (window heatmap expectation).

Coordinates: a coarse cell (cx, cy) of stride 8 covers network-image pixels [8cx, 8cx + 8) x [8cy, 8cy + 8);
a fine pixel f of stride 2 has its centre at 2f + 1. The w x w fine window of a coarse cell starts at fine
pixel 4cx (``origin="corner"``, the first design: for w = 5 it covers image x in [8cx, 8cx + 10), so a point in
the left or upper neighbour cell cannot be reached) or at 4cx + 2 - w // 2 (``"centre"``: centred on the cell
for even w, e.g. w = 8 covers [8cx - 4, 8cx + 12), half of each neighbour; one pixel right of centre for odd w).

Dustbins (``dustbin=True``, after SuperGlue): one learned score is appended as an extra cell to the softmax over
cells and as an extra point to the softmax over points, so that a point seen nowhere (or a cell that shows no
point) can put its mass there; S(i, j) is the product of the two softmaxes without the dustbin entries.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .attention import AttentionLayer


def dual_softmax(sim_BLS: torch.Tensor, mask_BS: torch.Tensor | None = None) -> torch.Tensor:
    """S = softmax over image cells x softmax over scene points, (B, L, S); masked points get 0."""
    if mask_BS is not None:
        sim_BLS = sim_BLS.masked_fill(~mask_BS[:, None, :], float("-inf"))
    out = F.softmax(sim_BLS, 1) * F.softmax(sim_BLS, 2)
    return out.nan_to_num(0.0) if mask_BS is not None else out


def mutual_nearest(conf_BLS: torch.Tensor, threshold: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(b, i, j) of entries that are the maximum of their row and column and >= threshold."""
    mask = conf_BLS >= threshold
    mask &= conf_BLS == conf_BLS.max(2, keepdim=True).values
    mask &= conf_BLS == conf_BLS.max(1, keepdim=True).values
    b, i, j = torch.nonzero(mask, as_tuple=True)
    return b, i, j


class CoarseMatching(nn.Module):
    """Project both token sets to a shared space, cosine similarity / temperature, dual-softmax, MNN >= theta_c."""

    def __init__(self, dim: int, temperature: float = 0.1, threshold: float = 0.3, dustbin: bool = False):
        super().__init__()
        self.proj_img = nn.Linear(dim, dim)
        self.proj_pts = nn.Linear(dim, dim)
        self.temperature, self.threshold = temperature, threshold
        self.bin_score = nn.Parameter(torch.tensor(1.0)) if dustbin else None

    def similarity(self, img_BLC: torch.Tensor, pts_BSC: torch.Tensor) -> torch.Tensor:
        """Cosine similarity / temperature, (B, L, S)."""
        a = F.normalize(self.proj_img(img_BLC), dim=-1)
        b = F.normalize(self.proj_pts(pts_BSC), dim=-1)
        return torch.einsum("blc,bsc->bls", a, b) / self.temperature

    def confidence(self, img_BLC: torch.Tensor, pts_BSC: torch.Tensor, mask_BS=None) -> torch.Tensor:
        sim = self.similarity(img_BLC, pts_BSC)
        if self.bin_score is None:
            return dual_softmax(sim, mask_BS)  # (B, L, S)
        if mask_BS is not None:
            sim = sim.masked_fill(~mask_BS[:, None, :], float("-inf"))
        return self._log_parts(sim)[0].exp().nan_to_num(0.0)

    def _log_parts(self, sim: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Dustbin dual-softmax: log S (B, L, S), log P(point j in no cell) (B, S), log P(cell i shows no point)
        (B, L)."""
        B, L, S = sim.shape
        z = self.bin_score.to(sim.dtype)
        over_cells = F.log_softmax(torch.cat([sim, z.expand(B, 1, S)], 1), 1)  # (B, L + 1, S)
        over_pts = F.log_softmax(torch.cat([sim, z.expand(B, L, 1)], 2), 2)    # (B, L, S + 1)
        return over_cells[:, :L] + over_pts[:, :, :S], over_cells[:, L], over_pts[:, :, S]

    def log_confidence(self, img_BLC: torch.Tensor, pts_BSC: torch.Tensor):
        """log S, computed stably from the logits (for the training loss: S itself underflows at first). With
        dustbins: (log S, log point-to-dustbin (B, S), log cell-to-dustbin (B, L))."""
        sim = self.similarity(img_BLC, pts_BSC)
        if self.bin_score is None:
            return F.log_softmax(sim, 1) + F.log_softmax(sim, 2)
        return self._log_parts(sim)

    def forward(self, img_BLC, pts_BSC, mask_BS=None, threshold: float | None = None):
        conf = self.confidence(img_BLC, pts_BSC, mask_BS)
        b, i, j = mutual_nearest(conf, self.threshold if threshold is None else threshold)
        return conf, b, i, j, conf[b, i, j]


def window_coords(window: int, device=None) -> torch.Tensor:
    """Offsets of the w x w window's fine-pixel centres from the window's first fine pixel's corner, image
    pixels: (w*w, 2)."""
    d = torch.arange(window, device=device, dtype=torch.float32) * 2 + 1
    yy, xx = torch.meshgrid(d, d, indexing="ij")
    return torch.stack([xx.reshape(-1), yy.reshape(-1)], -1)


def near_peak(heat_MK: torch.Tensor, window: int) -> torch.Tensor:
    """The heatmaps (M, w*w, rows y) kept on the 3 x 3 fine pixels around each one's maximum and renormalised:
    their expectation is a local one, not pulled towards the window's centre by mass elsewhere (the model
    setting ``fine_readout = "peak"``; EXPERIMENTS.md, H-PK)."""
    k = heat_MK.argmax(-1)
    g = torch.arange(window, device=heat_MK.device)
    near = ((g[None, :] - (k % window)[:, None]).abs() <= 1)[:, None, :] & \
        ((g[None, :] - (k // window)[:, None]).abs() <= 1)[:, :, None]  # (M, w rows y, w)
    heat = heat_MK * near.reshape(len(k), -1)
    return heat / heat.sum(-1, keepdim=True)


class FineMatching(nn.Module):
    """Per coarse match: self-attention over the w x w fine window, heatmap of dot products with the
    linearly mapped 3D feature (plus, with ``anchor_dim``, the anchor Gaussian's own feature), expected location
    and per-axis variance (image pixels of the network input)."""

    def __init__(self, coarse_dim: int, fine_dim: int, window: int = 5, heads: int = 4, origin: str = "corner",
                 anchor_dim: int = 0, readout: str = "mean"):
        super().__init__()
        self.window, self.origin = window, origin
        self.readout = readout  # mean: the heatmap's expectation | peak: the expectation near its maximum
        self.attn = AttentionLayer(fine_dim, heads, "full")
        self.proj3d = nn.Linear(coarse_dim, fine_dim)
        self.proj_anchor = nn.Linear(anchor_dim, fine_dim) if anchor_dim else None

    def _pads(self) -> tuple[int, int]:
        """Fine pixels of padding before and after, so that window k of the unfold starts at 4k - before."""
        w = self.window
        before = max(w // 2 - 2, 0) if self.origin == "centre" else 0
        return before, max(w - 4 - before, 0)

    def windows(self, fine_BCHW: torch.Tensor, b_ids: torch.Tensor, i_ids: torch.Tensor) -> torch.Tensor:
        """(M, C_f, w*w) fine features of each match's window (zeros outside the image)."""
        w = self.window
        a, z = self._pads()
        x = F.pad(fine_BCHW, (a, z, a, z))
        cols = F.unfold(x, kernel_size=w, stride=4)  # (B, C*w*w, Hc*Wc)
        B, _, L = cols.shape
        return cols.view(B, -1, w * w, L)[b_ids, :, :, i_ids]  # (M, C, w*w)

    def forward(self, fine_BCHW: torch.Tensor, pts_feat_MC: torch.Tensor, b_ids: torch.Tensor,
                i_ids: torch.Tensor, coarse_w: int, anchor_MA: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> expected (M, 2) xy, clamped into the image, and per-axis variance (M, 2) in network-image pixels."""
        xy, var, _, _ = self.heatmap(fine_BCHW, pts_feat_MC, b_ids, i_ids, coarse_w, anchor_MA)
        # A border cell's window reaches past the image (zero padding), and heatmap mass there put a point outside
        # it (issue 48: y = 483.87 in a 480-row query). The point is clamped into the network image [0, W] x [0, H]
        # (the fine map is W/2 x H/2) here, before match undoes the resize; interior points are unchanged, and
        # training reads heatmap() unclamped.
        size = xy.new_tensor([2 * fine_BCHW.shape[-1], 2 * fine_BCHW.shape[-2]])
        return torch.minimum(xy.clamp(min=0.0), size), var

    def heatmap(self, fine_BCHW: torch.Tensor, pts_feat_MC: torch.Tensor, b_ids: torch.Tensor,
                i_ids: torch.Tensor, coarse_w: int, anchor_MA: torch.Tensor | None = None,
                readout: str | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> expected xy (M, 2), per-axis variance (M, 2), the heatmap's logits (M, w*w) and each window's
        origin (M, 2: image pixels of its first fine pixel's corner; fine pixel k of a row has its centre at
        origin + 2k + 1), for a loss on the heatmap itself (:func:`..losses.fine_heatmap_loss`). ``readout``
        overrides the module's (training reads the whole window's expectation, whatever inference uses)."""
        if len(b_ids) == 0:
            z = fine_BCHW.new_zeros((0, 2))
            return z, z, fine_BCHW.new_zeros((0, self.window ** 2)), z
        win = self.windows(fine_BCHW, b_ids, i_ids)  # (M, C, w*w)
        win = win.transpose(1, 2)  # (M, w*w, C)
        win = self.attn(win, win)
        f3d = self.proj3d(pts_feat_MC)  # (M, C)
        if self.proj_anchor is not None:
            f3d = f3d + self.proj_anchor(anchor_MA)
        logits = torch.einsum("mkc,mc->mk", win, f3d) / win.shape[-1] ** 0.5  # (M, w*w)
        heat = F.softmax(logits, -1)
        if (readout or self.readout) == "peak":
            heat = near_peak(heat, self.window)
        offs = window_coords(self.window, fine_BCHW.device)  # (w*w, 2)
        origin = torch.stack([i_ids % coarse_w, i_ids // coarse_w], -1).float() * 8 - 2 * self._pads()[0]  # (M, 2)
        rel = heat @ offs  # (M, 2)
        var = (heat[:, :, None] * (offs[None] - rel[:, None]) ** 2).sum(1)  # (M, 2)
        return origin + rel, var, logits, origin
