"""3D-2D feature alignment: LoFTR-style interleaved self- and cross-attention with positional encodings."""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import ATTN_BACKENDS


def sine_encoding_2d(dim: int, h: int, w: int, device=None) -> torch.Tensor:
    """LoFTR's 2D sine positional encoding for an h x w grid: (dim, h, w); dim a multiple of 4."""
    y = torch.arange(h, device=device, dtype=torch.float32)[:, None].expand(h, w)
    x = torch.arange(w, device=device, dtype=torch.float32)[None, :].expand(h, w)
    div = torch.exp(torch.arange(0, dim // 2, 2, device=device).float() * (-math.log(10000.0) / (dim // 2)))
    div = div[:, None, None]  # (dim/4, 1, 1)
    pe = torch.zeros(dim, h, w, device=device)
    pe[0::4] = torch.sin(x[None] * div)
    pe[1::4] = torch.cos(x[None] * div)
    pe[2::4] = torch.sin(y[None] * div)
    pe[3::4] = torch.cos(y[None] * div)
    return pe


class PointEncoding(nn.Module):
    """Learned encoding of xyz normalised by the scene's robust bounds: MLP((xyz - centre) / extent), or with
    ``fourier`` > 0 bands MLP([x, sin(2^k pi x), cos(2^k pi x)] for k < bands), whose high frequencies let the
    MLP tell apart points a voxel apart (a plain MLP of xyz learns such fine detail slowly: spectral bias)."""

    def __init__(self, dim: int, hidden: int = 64, fourier: int = 0):
        super().__init__()
        self.fourier = fourier
        self.register_buffer("freqs", (2.0 ** torch.arange(fourier)) * math.pi, persistent=False)
        self.mlp = nn.Sequential(nn.Linear(3 + 6 * fourier, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, hidden),
                                 nn.ReLU(inplace=True), nn.Linear(hidden, dim))

    def forward(self, xyz_N3: torch.Tensor, centre_3: torch.Tensor, extent: float) -> torch.Tensor:
        x = (xyz_N3 - centre_3) / extent
        if self.fourier:
            a = (x[:, :, None] * self.freqs).flatten(1)  # (N, 3 * bands)
            x = torch.cat([x, torch.sin(a), torch.cos(a)], 1)
        return self.mlp(x)  # (N, dim)


def linear_attention(q, k, v, eps: float = 1e-6):
    """Katharopoulos et al. linear attention with the elu + 1 feature map. (B, L, H, D) -> (B, L, H, D)."""
    q, k = F.elu(q) + 1, F.elu(k) + 1
    kv = torch.einsum("bshd,bshv->bhdv", k, v / v.shape[1])  # (B, H, D, D)
    z = 1.0 / (torch.einsum("blhd,bhd->blh", q, k.sum(1)) + eps)  # (B, L, H)
    return torch.einsum("blhd,bhdv,blh->blhv", q, kv, z) * v.shape[1]


def full_attention(q, k, v):
    """Softmax attention through torch SDPA. (B, L, H, D) -> (B, L, H, D)."""
    return F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)).transpose(1, 2)


class AttentionLayer(nn.Module):
    """One LoFTR encoder layer: message = attn(x, source); x + norm(mlp([x, norm(merge(message))]))."""

    def __init__(self, dim: int, heads: int, backend: str):
        super().__init__()
        if backend not in ("linear", "full"):
            raise ValueError(f"attention backend {backend!r}: expected 'linear' or 'full'")
        self.heads, self.backend = heads, backend
        self.q, self.k, self.v = (nn.Linear(dim, dim, bias=False) for _ in range(3))
        self.merge = nn.Linear(dim, dim, bias=False)
        self.mlp = nn.Sequential(nn.Linear(2 * dim, 2 * dim, bias=False), nn.ReLU(inplace=True),
                                 nn.Linear(2 * dim, dim, bias=False))
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)

    def forward(self, x_BLC: torch.Tensor, source_BSC: torch.Tensor) -> torch.Tensor:
        B, L, C = x_BLC.shape
        h = self.heads
        q = self.q(x_BLC).view(B, L, h, C // h)
        k = self.k(source_BSC).view(B, -1, h, C // h)
        v = self.v(source_BSC).view(B, -1, h, C // h)
        attn = linear_attention if self.backend == "linear" else full_attention
        msg = self.norm1(self.merge(attn(q, k, v).reshape(B, L, C)))
        return x_BLC + self.norm2(self.mlp(torch.cat([x_BLC, msg], -1)))


def layer_backend(backend: str, i: int) -> str:
    """The attention of the aligner's layer i (even: self, odd: cross) under ``backend``: full (softmax, SDPA)
    or linear everywhere, or mixed: linear in the self layers, softmax in the cross layers, where a token must
    pick its counterparts in the other stream by content (elu + 1 attention averages over them)."""
    if backend == "mixed":
        return "full" if i % 2 else "linear"
    return backend


def _self_once(layer: AttentionLayer, x_BSC: torch.Tensor) -> torch.Tensor:
    """``layer(x, x)``, computed once when the batch holds one tensor B times (an ``expand``: the scene tokens
    of B views of one scene before the first cross layer) and expanded again: the same values and gradients,
    for 1/B of the work (a training step's scene self-attention ran 4 times over the same 2,048 tokens)."""
    if x_BSC.shape[0] > 1 and x_BSC.stride(0) == 0:
        one = x_BSC[:1]
        return layer(one, one).expand_as(x_BSC)
    return layer(x_BSC, x_BSC)


class Aligner(nn.Module):
    """``pairs`` x (self, cross) layers over image tokens (B, L, C) and scene tokens (B, S, C). With
    ``shared`` (the first design) both streams go through the same layers; otherwise the scene stream has its
    own (``layers3d``), as the image and the point cloud are different things to describe. ``backend``: see
    :func:`layer_backend`."""

    def __init__(self, dim: int, heads: int, pairs: int, backend: str, shared: bool = True):
        super().__init__()
        if backend not in ATTN_BACKENDS:
            raise ValueError(f"attention backend {backend!r}: expected one of {', '.join(ATTN_BACKENDS)}")
        kinds = [layer_backend(backend, i) for i in range(2 * pairs)]
        self.layers = nn.ModuleList(AttentionLayer(dim, heads, k) for k in kinds)
        self.layers3d = None if shared else nn.ModuleList(AttentionLayer(dim, heads, k) for k in kinds)

    def scene_self(self, pts_BSC: torch.Tensor) -> torch.Tensor:
        """The scene stream after the first (self) layer: it depends on the scene alone, so that a scene's is
        computed once for every image aligned with it (:meth:`forward`'s ``scene_self``)."""
        return _self_once((self.layers3d or self.layers)[0], pts_BSC)

    def forward(self, img_BLC: torch.Tensor, pts_BSC: torch.Tensor | None,
                scene_self: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``scene_self``: :meth:`scene_self` of the scene tokens, given instead of them (``pts_BSC`` None)."""
        for i, (layer, layer3d) in enumerate(zip(self.layers, self.layers3d or self.layers)):
            if i == 0 and scene_self is not None:
                img_BLC, pts_BSC = layer(img_BLC, img_BLC), scene_self
            elif i % 2 == 0:  # self
                img_BLC, pts_BSC = layer(img_BLC, img_BLC), _self_once(layer3d, pts_BSC)
            else:  # cross: both sides read the other's features from before this layer
                img_BLC, pts_BSC = layer(img_BLC, pts_BSC), layer3d(pts_BSC, img_BLC)
        return img_BLC, pts_BSC
