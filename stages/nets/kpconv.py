"""KPConv (rigid, Thomas et al. 2019) and a 3-stage KPFCNN encoder for Gaussians, in plain PyTorch.

Inputs come as a :class:`~stages.nets.pointops.Pyramid` (stacked batch, shadow-padded neighbour indices).
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


def kernel_points(radius: float) -> torch.Tensor:
    """15 fixed kernel points: the centre, 6 on the axes and 8 on the cube diagonals, at 2/3 of ``radius``.

    A symmetric stand-in for KPConv's optimized 15-point disposition (same count, same coverage shell).
    """
    axes = np.concatenate([np.eye(3), -np.eye(3)])
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64) / math.sqrt(3)
    pts = np.concatenate([np.zeros((1, 3)), axes, corners]) * (2.0 / 3.0) * radius
    return torch.tensor(pts, dtype=torch.float32)  # (15, 3)


class KPConv(nn.Module):
    """Rigid KPConv with linear kernel influence max(0, 1 - d / sigma), normalised by the neighbour count.

    The kernel is defined relative to ``radius`` = 1; positions are divided by the stage radius, so one
    module works at any scene scale.
    """

    def __init__(self, in_dim: int, out_dim: int, sigma_ratio: float = 0.48, chunk: int = 16384):
        super().__init__()
        self.register_buffer("kernel", kernel_points(1.0), persistent=False)  # (K, 3)
        K = self.kernel.shape[0]
        self.weight = nn.Parameter(torch.empty(K, in_dim, out_dim))
        nn.init.kaiming_uniform_(self.weight.view(K * in_dim, out_dim).T, a=math.sqrt(5))
        self.sigma = sigma_ratio
        self.chunk = chunk

    def influence(self, q_pts_M3: torch.Tensor, s_pts_N3: torch.Tensor, neighbors_MH: torch.Tensor,
                  radius: float | torch.Tensor) -> torch.Tensor:
        """(M, K, H) kernel influence of each neighbour on each kernel point: geometry only (no weights), so one
        result serves every KPConv with the same points, neighbours and radius (one, or one per query (M,))."""
        with torch.no_grad():
            per_query = _per_query(radius)
            r = radius if per_query else float(radius)
            s_pts = torch.cat([s_pts_N3, s_pts_N3.new_full((1, 3), 1e6)], 0)  # (N+1, 3), shadow far away
            if not per_query:  # the same result as the division below, in the order earlier models ran it
                s_pts, q_pts = s_pts / r, q_pts_M3 / r
            else:
                q_pts = q_pts_M3
            outs = []
            for a in range(0, q_pts.shape[0], self.chunk):
                rel = s_pts[neighbors_MH[a:a + self.chunk]] - q_pts[a:a + self.chunk, None, :]  # (m, H, 3)
                if per_query:
                    rel = rel / r[a:a + self.chunk, None, None]
                dist = torch.linalg.norm(rel[:, :, None, :] - self.kernel, dim=-1)  # (m, H, K)
                outs.append(torch.clamp(1.0 - dist / self.sigma, min=0.0).transpose(1, 2))  # (m, K, H)
            K, H = self.kernel.shape[0], neighbors_MH.shape[1]
            return torch.cat(outs, 0) if outs else q_pts.new_zeros((0, K, H))

    def gather(self, feats_NC: torch.Tensor, neighbors_MH: torch.Tensor, influence_MKH: torch.Tensor
               ) -> torch.Tensor:
        """(M, K, Cin): each kernel point's influence-weighted sum of its neighbours' features."""
        feats = _pad(feats_NC)
        outs = [torch.bmm(influence_MKH[a:a + self.chunk], feats[neighbors_MH[a:a + self.chunk]])
                for a in range(0, neighbors_MH.shape[0], self.chunk)]
        return torch.cat(outs, 0) if outs else feats_NC.new_zeros((0, self.weight.shape[0], feats_NC.shape[1]))

    def forward(self, q_pts_M3: torch.Tensor, s_pts_N3: torch.Tensor, neighbors_MH: torch.Tensor,
                feats_NC: torch.Tensor, radius: float, influence: torch.Tensor | None = None,
                gathered: torch.Tensor | None = None) -> torch.Tensor:
        """q_pts (M, 3), s_pts (N, 3), neighbors (M, H) into s_pts (N = shadow), feats (N, Cin) -> (M, Cout).

        ``influence`` (from :meth:`influence`) or ``gathered`` (from :meth:`gather`, for inputs that are constant)
        skip what they hold; the result is the same. Without them, chunk by chunk (memory bounded by the chunk)."""
        N = s_pts_N3.shape[0]
        K, Cin, Cout = self.weight.shape
        W = self.weight.reshape(K * Cin, Cout)
        if gathered is not None:
            out = gathered.reshape(-1, K * Cin) @ W  # (M, Cout)
        else:
            feats, outs = _pad(feats_NC), []
            for a in range(0, q_pts_M3.shape[0], self.chunk):
                inds = neighbors_MH[a:a + self.chunk]  # (m, H)
                r = radius[a:a + self.chunk] if _per_query(radius) else radius
                w = influence[a:a + self.chunk] if influence is not None else \
                    self.influence(q_pts_M3[a:a + self.chunk], s_pts_N3, inds, r)  # (m, K, H)
                outs.append(torch.bmm(w, feats[inds]).reshape(-1, K * Cin) @ W)  # (m, Cout)
            out = torch.cat(outs, 0) if outs else feats_NC.new_zeros((0, Cout))
        count = (neighbors_MH < N).sum(1, keepdim=True).clamp(min=1)  # (M, 1)
        return out / count


def _per_query(radius) -> bool:
    """A radius per query point (the adaptive layout) rather than one for all."""
    return torch.is_tensor(radius) and radius.ndim > 0


def _pad(feats_NC: torch.Tensor) -> torch.Tensor:
    """(N+1, C): the features with a zero row at the shadow index."""
    return torch.cat([feats_NC, feats_NC.new_zeros((1, feats_NC.shape[1]))], 0)


class StackedGroupNorm(nn.Module):
    """GroupNorm over the points of each cloud of a stacked batch separately (a batch never mixes scenes)."""

    def __init__(self, groups: int, dim: int):
        super().__init__()
        self.norm = nn.GroupNorm(groups, dim)

    def forward(self, x_NC: torch.Tensor, lengths: list[int]) -> torch.Tensor:
        parts = torch.split(x_NC, lengths, 0)
        return torch.cat([self.norm(p.T[None])[0].T if len(p) else p for p in parts], 0)


class UnaryBlock(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, groups: int, relu: bool = True):
        super().__init__()
        self.lin = nn.Linear(in_dim, out_dim, bias=False)
        self.norm = StackedGroupNorm(groups, out_dim)
        self.relu = relu

    def forward(self, x, lengths):
        x = self.norm(self.lin(x), lengths)
        return F.leaky_relu(x, 0.1) if self.relu else x


class ConvBlock(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, groups: int):
        super().__init__()
        self.conv = KPConv(in_dim, out_dim)
        self.norm = StackedGroupNorm(groups, out_dim)

    def forward(self, q, s, nb, x, radius, lengths, influence=None, gathered=None):
        return F.leaky_relu(self.norm(self.conv(q, s, nb, x, radius, influence, gathered), lengths), 0.1)


class ResidualBlock(nn.Module):
    """KPConv bottleneck block (unary -> KPConv -> unary, plus shortcut); ``strided`` pools to coarser points."""

    def __init__(self, in_dim: int, out_dim: int, groups: int, strided: bool = False):
        super().__init__()
        mid = out_dim // 4
        self.unary1 = UnaryBlock(in_dim, mid, groups) if in_dim != mid else None
        self.conv = KPConv(mid, mid)
        self.norm = StackedGroupNorm(groups, mid)
        self.unary2 = UnaryBlock(mid, out_dim, groups, relu=False)
        self.shortcut = UnaryBlock(in_dim, out_dim, groups, relu=False) if in_dim != out_dim else None
        self.strided = strided

    def forward(self, q, s, nb, x, radius, q_lengths, s_lengths, influence=None):
        h = self.unary1(x, s_lengths) if self.unary1 is not None else x
        h = F.leaky_relu(self.norm(self.conv(q, s, nb, h, radius, influence), q_lengths), 0.1)
        h = self.unary2(h, q_lengths)
        sc = x
        if self.strided:  # max-pool the input over each coarse point's neighbourhood
            padded = torch.cat([x, x.new_full((1, x.shape[1]), -1e4)], 0)
            sc = padded[nb].max(1).values
            sc = torch.where(sc <= -1e4, torch.zeros_like(sc), sc)
        if self.shortcut is not None:
            sc = self.shortcut(sc, q_lengths)
        return F.leaky_relu(h + sc, 0.1)


class KPFCNNEncoder(nn.Module):
    """Three KPConv stages with ``dims`` output channels, downsampling between stages (paper: 128/256/512).

    Returns the features of the last stage's points (N_g, dims[-1]) and of the first stage's, one per input
    Gaussian (N_0, dims[0]).
    """

    def __init__(self, in_dim: int, dims: tuple[int, int, int] = (128, 256, 512), groups: int = 32):
        super().__init__()
        c1, c2, c3 = dims
        self.s1 = nn.ModuleList([ConvBlock(in_dim, c1 // 2, groups), ResidualBlock(c1 // 2, c1, groups)])
        self.s2 = nn.ModuleList([ResidualBlock(c1, c1, groups, strided=True), ResidualBlock(c1, c2, groups),
                                 ResidualBlock(c2, c2, groups)])
        self.s3 = nn.ModuleList([ResidualBlock(c2, c2, groups, strided=True), ResidualBlock(c2, c3, groups),
                                 ResidualBlock(c3, c3, groups)])

    def forward(self, feats_NC: torch.Tensor, points: list[torch.Tensor], neighbors: list[torch.Tensor],
                pools: list[torch.Tensor], lengths: list[list[int]], radii: list, cache: dict | None = None,
                pool_radii: list | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``cache``: a dict kept with one scene input (empty the first time), where what depends only on the
        scene (each neighbourhood's kernel influences, the first layer's weighted input, which has no weights
        before it) is stored and read back, so that training steps on the same scene input skip it (the stage-0
        geometry was ~half of the encoder's forward time at 80K Gaussians, BENCHMARKS.md). Same result.
        ``radii[s]`` is stage s's KPConv radius, one or one per point; ``pool_radii[s]`` that of each stage-(s+1)
        point's pooling from stage s (None: ``radii[s]``, the uniform pyramid's)."""
        p, nb, pl, ln, r = points, neighbors, pools, lengths, radii
        pr = pool_radii if pool_radii is not None else r[:-1]
        c = cache

        def infl(key, conv, q, s_, n, rad):  # None without a cache: each KPConv computes its own, chunk by chunk
            if c is not None and key not in c:
                c[key] = conv.influence(q, s_, n, rad)
            return None if c is None else c[key]

        i0 = infl(("nb", 0), self.s1[0].conv, p[0], p[0], nb[0], r[0])
        frozen = c is not None and not any(w.requires_grad for w in self.s1.parameters())
        if frozen and "stage0" in c:  # stage 0's weights cannot change: neither can its output on this input
            x = x1 = c["stage0"]
        else:
            if c is not None and "input" not in c:  # the input features are constant: so is the first gathered input
                with torch.no_grad():
                    c["input"] = self.s1[0].conv.gather(feats_NC, nb[0], i0)
            x = self.s1[0](p[0], p[0], nb[0], feats_NC, r[0], ln[0], gathered=None if c is None else c["input"])
            x = x1 = self.s1[1](p[0], p[0], nb[0], x, r[0], ln[0], ln[0], influence=i0)  # (N0, c1)
            if frozen:
                c["stage0"] = x1.detach()
        for s, blocks in ((1, self.s2), (2, self.s3)):
            ip = infl(("pool", s), blocks[0].conv, p[s], p[s - 1], pl[s - 1], pr[s - 1])
            x = blocks[0](p[s], p[s - 1], pl[s - 1], x, pr[s - 1], ln[s], ln[s - 1], influence=ip)  # pool to s
            i_s = infl(("nb", s), blocks[1].conv, p[s], p[s], nb[s], r[s])
            for blk in blocks[1:]:
                x = blk(p[s], p[s], nb[s], x, r[s], ln[s], ln[s], influence=i_s)
        return x, x1  # (N_g, c3), (N0, c1)
