"""GSVisLoc: KPConv scene encoder + ConvFormer image encoder, 3D-2D alignment, coarse and fine matching.

What each step adds (B images, L = H/8 * W/8 image tokens, S = N_g scene tokens):
  encode_scene  Gaussians (N, 57 features) -> points Q (S, 3), features F_s (S, C_c), and with
                fine_query="anchor" each point's anchor feature A (S, C_1)                [query-independent]
  image         image (B, 3, H, W) -> coarse (B, C_c, H/8, W/8) + 2D sine PE, fine (B, C_f, H/2, W/2)
  align         (B, L, C_c), (B, S, C_c) + learned PE of normalised xyz -> aligned tokens, same shapes
  coarse        dual-softmax confidence (B, L, S), mutual nearest neighbours >= theta_c -> (b, i, j)
  fine          per match: w x w window self-attention, heatmap -> expected xy (M, 2) and variance (M, 2)

Anchors (``anchor="gaussian"``): a last-stage point stands for a voxel of ~N/N_g Gaussians; its 3D position is
that of the real Gaussian nearest to the voxel's centroid (its anchor), because the centroid is nowhere in the
image while a Gaussian is drawn where it projects. The anchor's position is used for ground truth, the fine
target, the positional encoding and PnP; with ``fine_query="anchor"`` the fine heatmap's query also gets the
anchor's first-stage KPConv feature (its own attributes and neighbourhood at the finest radius).

Ablations (paper Table 5, ``ModelConfig.scene_encoder`` / ``align``); the modules an ablation removes are not
created, so its checkpoint holds only the weights it uses:
  scene_encoder="linear"  no KPConv: S Gaussians sampled by :func:`sample_gaussians`, each one's 57 features
                          through a single nn.Linear(57, C_c); the points Q are those Gaussians' means
  align=False             no Aligner and no positional encodings: the coarse dual-softmax (with its two
                          projections) runs on the image encoder's coarse map and F_s as they come
  fine_level=False        coarse only: no fine heads and no fine (FPN) image path; a match's 2D point is the
                          centre of its coarse cell, its variance that of a uniform position in the cell
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn

from ..gaussians.model import SH_C0, Gaussians
from .attention import Aligner, PointEncoding, sine_encoding_2d
from .config import ModelConfig
from .image import ImageEncoder
from .kpconv import KPFCNNEncoder
from .matching import CoarseMatching, FineMatching
from .pointops import Pyramid, build_adaptive_pyramid, build_pyramid, voxel_for_count

IN_DIM = 1 + 1 + 48 + 4 + 3  # constant, opacity, SH (degree 3, zero-padded), quaternion, log-scale
# the encoder's input width per ModelConfig.scene_features ("invariant": constant, opacity, DC colour, sorted
# log-scales, the normal's outer product)
IN_DIMS = {"raw": IN_DIM, "invariant": 1 + 1 + 3 + 3 + 6}
CELL = 8  # coarse stride
CELL_VARIANCE = CELL ** 2 / 12.0  # per-axis variance of a point uniform in a coarse cell (image pixels^2)


def gaussian_features(g: Gaussians, voxel0: float, kind: str = "raw") -> np.ndarray:
    """(N, 57) float32 encoder input; each group scaled to about unit range so that none dominates.

    constant 1 | 2 * (opacity - 0.5) | 2 * (DC colour - 0.5) (3) and 2 * SH_C0 * higher SH (45), zero-padded
    to degree 3 | unit quaternion with w >= 0 (4) | log(scale / voxel0) / 2 (3, unit-free).
    ``kind="invariant"``: :func:`invariant_features` (N, 14) instead.
    """
    if kind == "invariant":
        return invariant_features(g, voxel0)
    if kind != "raw":
        raise ValueError(f"scene features {kind!r}: expected one of {', '.join(IN_DIMS)}")
    n, k = len(g), g.sh_NK3.shape[1]
    sh = np.zeros((n, 16, 3), np.float32)
    sh[:, 0] = 2.0 * (SH_C0 * g.sh_NK3[:, 0] + 0.5 - 0.5)
    sh[:, 1:k] = 2.0 * SH_C0 * g.sh_NK3[:, 1:]
    q = g.quats_N4 * np.where(g.quats_N4[:, :1] < 0, -1.0, 1.0).astype(np.float32)
    log_s = np.log(np.maximum(g.scales_N3, 1e-12) / voxel0) / 2.0
    return np.concatenate([np.ones((n, 1)), 2.0 * (g.opacities_N[:, None] - 0.5), sh.reshape(n, 48), q, log_s],
                          1).astype(np.float32)


def invariant_features(g: Gaussians, voxel0: float) -> np.ndarray:
    """(N, 14) float32 encoder input that describes each Gaussian's shape and colour, not how it is written down.

    constant 1 | 2 * (opacity - 0.5) | 2 * (DC colour - 0.5) (3: the view-independent colour; the higher SH
    bands are directions in the world's axes) | log(scale / voxel0) / 2 sorted ascending (3: no axis order) |
    the outer product n n^T of the unit normal n, the axis of the smallest scale (xx, yy, zz, and sqrt(2) times
    xy, xz, yz: the same for n and -n). The quaternion is left out: a Gaussian has 8 or more quaternions (the
    sign, the order of its axes), and a flat one any rotation about its normal. The normal's product still turns
    with the scene's frame (as the KPConv kernel's axes do not): frame augmentation teaches the rest.
    """
    from ..geometry.poses import rotmat_from_wxyz

    n = len(g)
    dc = 2.0 * SH_C0 * g.sh_NK3[:, 0]
    order = np.argsort(g.scales_N3, axis=1)
    log_s = np.log(np.maximum(np.take_along_axis(g.scales_N3, order, 1), 1e-12) / voxel0) / 2.0
    R = rotmat_from_wxyz(g.quats_N4)  # (N, 3, 3): column i is the direction of scale i
    nrm = np.take_along_axis(R, order[:, None, :1], 2)[:, :, 0]  # (N, 3)
    x, y, z = nrm.T
    r2 = np.sqrt(2.0)
    nn = np.stack([x * x, y * y, z * z, r2 * x * y, r2 * x * z, r2 * y * z], 1)
    return np.concatenate([np.ones((n, 1)), 2.0 * (g.opacities_N[:, None] - 0.5), dc, log_s, nn],
                          1).astype(np.float32)


@dataclass
class SceneInput:
    """One scene ready for the encoder (numpy/scipy preprocessing done)."""

    features_NF: np.ndarray
    pyramid: Pyramid
    centre_3: np.ndarray   # robust centre of the means (1st/99th percentile box)
    extent: float          # diagonal of that box: the unit of the 3D positional encoding
    sample_ids: np.ndarray | None = None  # scene_encoder="linear": the sampled Gaussians (rows of stage 0)
    anchor_ids: np.ndarray | None = None  # anchor="gaussian": each last-stage point's anchor (rows of stage 0)

    def torch(self, device) -> dict:
        T = lambda a: torch.as_tensor(a, device=device)  # noqa: E731
        p = self.pyramid
        d = dict(feats=T(self.features_NF), points=[T(x) for x in p.points], neighbors=[T(x) for x in p.neighbors],
                 pools=[T(x) for x in p.pools], lengths=[x.tolist() for x in p.lengths],
                 # the adaptive layout: a radius per point; the grid: one per stage
                 radii=list(p.radii) if p.point_radii is None else [T(x) for x in p.point_radii],
                 pool_radii=None if p.pool_radii is None else [T(x) for x in p.pool_radii])
        if self.sample_ids is not None:
            d["sample_ids"] = T(self.sample_ids)
        if self.anchor_ids is not None:
            d["anchor_ids"] = T(self.anchor_ids)
        return d


def sample_gaussians(pyramid: Pyramid) -> np.ndarray:
    """Rows (ascending, unique) of the Gaussians nearest to each of the pyramid's last-stage points.

    The "no 3D encoder" ablation's N_g points. Taken this way (rather than N_g Gaussians drawn at random) they
    have the KPConv encoder's count and even spatial spread, so the ablation changes only how a point is
    described (one Gaussian's own features instead of an encoded neighbourhood), not where the points are; and
    each is a real Gaussian, mean and features. Two voxel centres rarely share their nearest Gaussian; such
    duplicates are merged, so S can be a little below the KPConv count.
    """
    from scipy.spatial import cKDTree

    _, idx = cKDTree(pyramid.points[0]).query(pyramid.points[-1], k=1)
    return np.unique(idx)


def subsample_rows(n: int, count: int, seed: int = 0) -> np.ndarray | None:
    """Rows (ascending) of the seeded uniform subsample of ``count`` of ``n`` items, or None to keep them all."""
    return np.sort(np.random.default_rng(seed).choice(n, count, replace=False)) if n > count else None


def prepare_scene(g: Gaussians, cfg: ModelConfig, seed: int = 0) -> SceneInput:
    """Subsample to cfg.num_gaussians (seeded), then build the encoder's points for about cfg.num_points final
    ones: voxel sizes of a uniform grid (point_layout "grid") or octree leaves that follow the Gaussians
    ("adaptive"; their median sizes stand for the stage's voxel in the scale features and the GT tolerance)."""
    rows = subsample_rows(len(g), cfg.num_gaussians, seed)
    if rows is not None:
        g = g.subset(rows)
    if cfg.point_layout == "adaptive":
        pyr = build_adaptive_pyramid(g.means_N3, 3, cfg.num_points, cfg.conv_radius, list(cfg.max_neighbors))
    else:
        final_voxel = voxel_for_count(g.means_N3, cfg.num_points)
        pyr = build_pyramid(g.means_N3, np.array([len(g)]), 3, final_voxel, cfg.conv_radius,
                            list(cfg.max_neighbors))
    lo, hi = np.percentile(g.means_N3, [1, 99], axis=0)
    extent = float(np.linalg.norm(hi - lo)) or 1.0
    ids = sample_gaussians(pyr) if cfg.scene_encoder == "linear" else None
    anchors = None
    if cfg.anchor == "gaussian" and cfg.scene_encoder == "kpconv":
        from scipy.spatial import cKDTree

        anchors = cKDTree(pyr.points[0]).query(pyr.points[-1], k=1)[1].astype(np.int64)
    return SceneInput(gaussian_features(g, pyr.voxels[0], cfg.scene_features), pyr,
                      ((lo + hi) / 2).astype(np.float32), extent, ids, anchors)


class GSVisLoc(nn.Module):
    def __init__(self, cfg: ModelConfig, backbone_weights=None):
        super().__init__()
        self.cfg = cfg
        # the full model creates its modules in this order (the seeded initialisation depends on it)
        self.image_encoder = ImageEncoder(cfg.backbone, cfg.coarse_dim, cfg.fine_dim, backbone_weights,
                                          fine=cfg.fine_level)
        self.scene_proj: nn.Linear | None = None
        self.point_pe: PointEncoding | None = None
        self.aligner: Aligner | None = None
        if cfg.scene_encoder == "kpconv":
            self.scene_encoder = KPFCNNEncoder(IN_DIMS[cfg.scene_features], cfg.kp_dims, cfg.kp_groups)
            self.scene_proj = nn.Linear(cfg.kp_dims[-1], cfg.coarse_dim)
        else:  # ablation: a single linear layer from a Gaussian's features to C_c
            self.scene_encoder = nn.Linear(IN_DIMS[cfg.scene_features], cfg.coarse_dim)
        if cfg.align:
            self.point_pe = PointEncoding(cfg.coarse_dim, fourier=cfg.pe_bands)
            self.aligner = Aligner(cfg.coarse_dim, cfg.attn_heads, cfg.attn_pairs, cfg.attn_backend,
                                   shared=cfg.attn_shared)
        self.coarse = CoarseMatching(cfg.coarse_dim, cfg.temperature, cfg.threshold, cfg.dustbin)
        self.fine = None
        if cfg.fine_level:
            anchor_dim = cfg.kp_dims[0] if self.uses_anchor_features else 0
            self.fine = FineMatching(cfg.coarse_dim, cfg.fine_dim, cfg.window, cfg.fine_heads, cfg.window_origin,
                                     anchor_dim, cfg.fine_readout)

    @property
    def uses_anchor_features(self) -> bool:
        c = self.cfg
        return c.fine_level and c.fine_query == "anchor" and c.scene_encoder == "kpconv"

    def _geometry_cache(self, scene: SceneInput, feats: torch.Tensor) -> dict | None:
        """The encoder's cache of what depends only on ``scene`` (KPFCNNEncoder.forward), kept for the last scene
        input that training encoded: a training epoch encodes the same input at every step of its scene. One
        scene's worth (~250 MB at 80K Gaussians), dropped when another input, device or autocast state comes;
        none at inference, which encodes a scene once."""
        if not self.training:
            return None
        key = (feats.device, torch.is_autocast_enabled(feats.device.type))
        held = getattr(self, "_geo", None)
        if held is not None and held[0]() is scene and held[1] == key:
            return held[2]
        cache: dict = {}
        self._geo = (weakref.ref(scene), key, cache)
        return cache

    def encode_scene(self, scene: SceneInput) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """-> points Q (S, 3), features F_s (S, C_c) and anchor features (S, C_1) or None, of one scene."""
        t = scene.torch(next(self.parameters()).device)
        if self.cfg.scene_encoder == "linear":
            if "sample_ids" not in t:
                raise ValueError("this SceneInput has no sampled Gaussians: prepare it with the model's config")
            ids = t["sample_ids"]
            return t["points"][0][ids], self.scene_encoder(t["feats"][ids]), None
        f, f1 = self.scene_encoder(t["feats"], t["points"], t["neighbors"], t["pools"], t["lengths"], t["radii"],
                                   cache=self._geometry_cache(scene, t["feats"]), pool_radii=t["pool_radii"])
        if self.cfg.anchor == "centroid":
            return t["points"][-1], self.scene_proj(f), None
        if "anchor_ids" not in t:
            raise ValueError("this SceneInput has no anchors: prepare it with the model's config")
        a = t["anchor_ids"]
        return t["points"][0][a], self.scene_proj(f), (f1[a] if self.uses_anchor_features else None)

    def scene_tokens(self, points_S3: torch.Tensor, feats_SC: torch.Tensor, centre_3: torch.Tensor,
                     extent: float) -> torch.Tensor | None:
        """The part of :meth:`align` that depends on the scene alone (its tokens through the first self layer),
        (1, S, C), for :meth:`align`'s ``scene_tokens``; None without an aligner."""
        if self.aligner is None:
            return None
        return self.aligner.scene_self((feats_SC + self.point_pe(points_S3, centre_3, extent))[None])

    def align(self, image_B3HW: torch.Tensor, points_S3: torch.Tensor, feats_SC: torch.Tensor,
              centre_3: torch.Tensor, extent: float, image_features=None, scene_tokens: torch.Tensor | None = None):
        """-> aligned image tokens (B, L, C), scene tokens (B, S, C), fine map (B, C_f, H/2, W/2) or None (coarse
        only), coarse width. ``image_features``: ``image_encoder(image_B3HW)`` if already computed;
        ``scene_tokens``: :meth:`scene_tokens` of this scene if already computed (one scene, many images)."""
        B = image_B3HW.shape[0]
        # (B, C, H/8, W/8), (B, C_f, H/2, W/2)
        coarse, fine = self.image_encoder(image_B3HW) if image_features is None else image_features
        hc, wc = coarse.shape[-2:]
        if self.aligner is None:
            # ablation: the encoder outputs as they are. No positional encodings either: they are there for the
            # attention to relate tokens by position; added straight into a cosine similarity they would only
            # make it depend on a cell's place in the image (which changes with the pose) and on xyz, in two
            # unrelated codes that no layer is left to reconcile
            return coarse.flatten(2).transpose(1, 2), feats_SC[None].expand(B, -1, -1), fine, wc
        img = (coarse + sine_encoding_2d(coarse.shape[1], hc, wc, coarse.device)[None]).flatten(2).transpose(1, 2)
        if scene_tokens is not None:
            img, pts = self.aligner(img, None, scene_self=scene_tokens.expand(B, -1, -1))
        else:
            pts = (feats_SC + self.point_pe(points_S3, centre_3, extent))[None].expand(B, -1, -1)  # (B, S, C)
            img, pts = self.aligner(img, pts)  # (B, L, C), (B, S, C)
        return img, pts, fine, wc

    def forward(self, image_B3HW: torch.Tensor, points_S3: torch.Tensor, feats_SC: torch.Tensor,
                centre_3: torch.Tensor, extent: float, threshold: float | None = None,
                anchor_SA: torch.Tensor | None = None, image_features=None,
                pairs: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict:
        """Match B images against one encoded scene. Coordinates are network-image pixels (edges at integers);
        matches come sorted by decreasing confidence. ``image_features``: the images' ``image_encoder`` output,
        when it is already at hand (one query matched against several encodings of a scene). ``pairs``: the
        cells i (M,) and points j (M,) of the coarse matches, given instead of found as mutual nearest neighbours
        (guided matching, B = 1: the fine level places each point in the window of the given cell)."""
        if self.uses_anchor_features and anchor_SA is None:
            raise ValueError("this model's fine level needs the scene's anchor features (encode_scene's third output)")
        aligned = self.align(image_B3HW, points_S3, feats_SC, centre_3, extent, image_features)
        return self.match_aligned(aligned, points_S3, threshold, anchor_SA, pairs)

    def match_aligned(self, aligned: tuple, points_S3: torch.Tensor, threshold: float | None = None,
                      anchor_SA: torch.Tensor | None = None,
                      pairs: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict:
        """:meth:`forward` after :meth:`align` (its output ``aligned``): the coarse and fine levels, so that one
        alignment serves a query's first and guided match."""
        img, pts, fine, wc = aligned
        if pairs is None:
            conf, b, i, j, mconf = self.coarse(img, pts, threshold=threshold)
        else:
            if img.shape[0] != 1:
                raise ValueError("given pairs match one image at a time")
            conf = self.coarse.confidence(img, pts)
            i, j = pairs
            b = torch.zeros_like(i)
            mconf = conf[b, i, j]
        order = torch.argsort(mconf, descending=True, stable=True)
        b, i, j, mconf = b[order], i[order], j[order], mconf[order]
        xy, var = self.locate(fine, pts[b, j], b, i, wc, None if anchor_SA is None else anchor_SA[j])
        return dict(conf=conf, b=b, i=i, j=j, mconf=mconf, xy=xy, var=var, points3d=points_S3[j])

    def forward_train(self, image_B3HW, points_S3, feats_SC, centre_3, extent, fine_b=None, fine_i=None,
                      fine_j=None, anchor_SA=None) -> dict:
        """Training pass: log dual-softmax confidence (B, L, S) for the coarse loss (with dustbins: also the
        dustbin log-probabilities ``log_bin_pts`` (B, S) and ``log_bin_cells`` (B, L)), and the fine heads run at
        the given (ground-truth) pairs, so that the fine level learns before the coarse level is any good."""
        img, pts, fine, wc = self.align(image_B3HW, points_S3, feats_SC, centre_3, extent)
        lc = self.coarse.log_confidence(img, pts)
        out = dict(log_conf=lc) if isinstance(lc, torch.Tensor) else \
            dict(log_conf=lc[0], log_bin_pts=lc[1], log_bin_cells=lc[2])
        if fine_b is not None and len(fine_b) and self.fine is not None:
            out["xy"], out["var"], out["fine_logits"], out["fine_origin"] = self.fine.heatmap(
                fine, pts[fine_b, fine_j], fine_b, fine_i, wc, None if anchor_SA is None else anchor_SA[fine_j],
                readout="mean")
        return out

    def locate(self, fine_BCHW: torch.Tensor | None, pts_feat_MC: torch.Tensor, b_ids: torch.Tensor,
               i_ids: torch.Tensor, coarse_w: int, anchor_MA: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> xy (M, 2) and per-axis variance (M, 2) of each coarse match (network-image pixels): the fine
        level's, or the cell centre for a coarse-only model."""
        if self.fine is not None:
            return self.fine(fine_BCHW, pts_feat_MC, b_ids, i_ids, coarse_w, anchor_MA)
        xy = torch.stack([i_ids % coarse_w, i_ids // coarse_w], -1).to(pts_feat_MC.dtype) * CELL + CELL / 2
        return xy, torch.full((len(i_ids), 2), CELL_VARIANCE, dtype=xy.dtype, device=xy.device)
