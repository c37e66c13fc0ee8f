"""Training data: scenes (opacity-filtered Gaussians, depth maps), augmented views, the epoch's batches.

Every random choice is drawn from a generator seeded by (seed, epoch, step, ...), so that a resumed run takes
exactly the steps an unbroken one would.

Geometric augmentation: with probability ``augment`` a view is zoomed by z in [1, aug_zoom] about a random
centre (the crop stays inside the image) and rotated in-plane by up to ``aug_rotate`` degrees. Both are one
2 x 3 affine map A from original pixels to network pixels; the image is warped by A and the ground truth is
projected through the camera and then mapped by A (stages/data/gt.py), so image and targets move together
(an in-plane rotation about any point is what a camera rolled about its optical axis sees, for a pinhole camera
up to the principal point's offset; the map is exact for the targets whatever the camera). The image is first
resized with area interpolation to about the network scale (as inference resizes), then warped bilinearly.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import TrainConfig


def rng_for(*keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(k) & 0xFFFFFFFF for k in keys]))


@dataclass
class TrainScene:
    data: "SceneData"
    gaussians: "Gaussians"        # opacity-filtered: the encoder's input
    full: "Gaussians | None" = None  # all Gaussians: for rendering depth when the scene has none
    prepared: dict = field(default_factory=dict)  # epoch -> SceneInput


def encoder_rows(g, min_opacity: float) -> np.ndarray:
    """(N,) bool: the Gaussians the encoder is given, those at the model's opacity threshold (as prep-gs keeps for
    inference) with finite means."""
    return np.isfinite(g.means_N3).all(1) & (g.opacities_N >= min_opacity)


def load_train_scene(data, min_opacity: float, keep_full: bool = False) -> TrainScene:
    """The scene's Gaussians filtered at the model's opacity threshold (as prep-gs does for inference); all of them
    too when a view needs its depth rendered, or ``keep_full`` (to render views of its own)."""
    from ..gaussians import load_gaussians

    g = load_gaussians(data.ply)
    need_full = keep_full or any(v.depth_path is None for v in data.train)
    return TrainScene(data, g.subset(encoder_rows(g, min_opacity)), g if need_full else None)


def depth_cache_path(run_dir: Path, s: TrainScene, view) -> Path:
    return run_dir / "cache" / "depth" / s.data.name / (view.name.replace("/", "__") + ".npy")


def view_depth(run_dir: Path, s: TrainScene, view) -> np.ndarray:
    """The view's z-depth: the scene's own file, else rendered from the full 3DGS once and cached in the run."""
    if view.depth_path is not None:
        return np.load(view.depth_path)
    cache = depth_cache_path(run_dir, s, view)
    if cache.is_file():
        return np.load(cache)
    from ..artifacts import atomic_path
    from ..raster import render

    d = render(s.full, view.camera, view.cam_from_world).depth_HW.astype(np.float32)
    with atomic_path(cache) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, d)
    return d


def prepare_depths(run_dir: Path, scenes: list[TrainScene]) -> tuple[int, float]:
    """Render (and cache) every training view's missing depth up front; -> (maps rendered, seconds)."""
    t0, n = time.monotonic(), 0
    for s in scenes:
        for v in s.data.train:
            if v.depth_path is None and not depth_cache_path(run_dir, s, v).is_file():
                view_depth(run_dir, s, v)
                n += 1
    return n, time.monotonic() - t0


def augment_affine(cfg: TrainConfig, orig_wh: tuple[int, int], net_wh: tuple[int, int],
                   rng: np.random.Generator | None) -> np.ndarray:
    """2 x 3 map original pixels -> network pixels (edges at integers): a plain resize, or with probability
    ``cfg.augment`` a zoom about a random centre and an in-plane rotation about the network image's centre."""
    (W, H), (Wn, Hn) = orig_wh, net_wh
    sx, sy = Wn / W, Hn / H
    if rng is None or cfg.augment <= 0 or rng.uniform() >= cfg.augment:
        return np.array([[sx, 0.0, 0.0], [0.0, sy, 0.0]])
    z = rng.uniform(1.0, cfg.aug_zoom)
    half_w, half_h = W / (2 * z), H / (2 * z)  # the crop's half size, original pixels
    c = np.array([rng.uniform(half_w, W - half_w), rng.uniform(half_h, H - half_h)])
    a = math.radians(rng.uniform(-cfg.aug_rotate, cfg.aug_rotate))
    Rm = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    M = Rm @ np.diag([sx * z, sy * z])
    return np.c_[M, np.array([Wn / 2, Hn / 2]) - M @ c]


def warp_image(rgb_HW3: np.ndarray, A: np.ndarray, net_wh: tuple[int, int]) -> np.ndarray:
    """The network image: area-resize to about A's scale, then warp by the rest of A (float32 in [0, 1])."""
    import cv2

    H, W = rgb_HW3.shape[:2]
    Wn, Hn = net_wh
    if np.allclose(A, [[Wn / W, 0, 0], [0, Hn / H, 0]]):  # a plain resize, as inference does it
        return cv2.resize(rgb_HW3, (Wn, Hn), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    fx, fy = np.linalg.norm(A[:, 0]), np.linalg.norm(A[:, 1])  # network pixels per original pixel, per axis
    pw, ph = max(1, round(W * min(1.0, fx))), max(1, round(H * min(1.0, fy)))
    small = cv2.resize(rgb_HW3, (pw, ph), interpolation=cv2.INTER_AREA) if (pw, ph) != (W, H) else rgb_HW3
    B = A @ np.diag([W / pw, H / ph, 1.0])  # small-image pixels -> network pixels
    B_cv = B.copy()
    B_cv[:, 2] += B[:, :2] @ [0.5, 0.5] - 0.5  # OpenCV puts pixel centres at integers, we at +0.5
    out = cv2.warpAffine(small, B_cv, (Wn, Hn), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return out.astype(np.float32) / 255.0


def draw_colour(j: float, rng: np.random.Generator) -> tuple[float, float, float]:
    """A random (gain, bias, saturation) of strength j: gain and saturation in [1 - j, 1 + j], bias in
    [-j / 2, j / 2]."""
    gain, bias = rng.uniform(1 - j, 1 + j), rng.uniform(-j / 2, j / 2)
    return float(gain), float(bias), float(rng.uniform(1 - j, 1 + j))


def apply_colour(img: np.ndarray, colour: tuple[float, float, float]) -> np.ndarray:
    """gain * img + bias, then the saturation about each pixel's grey mean, clipped to [0, 1] (the scene's
    counterpart: stages.gaussians.transform.colour_transform)."""
    gain, bias, sat = colour
    img = img * gain + bias  # contrast, brightness
    grey = img.mean(2, keepdims=True)
    return np.clip(grey + (img - grey) * sat, 0, 1)  # saturation



def load_view(cfg: TrainConfig, view, net_wh: tuple[int, int], rng: np.random.Generator | None,
              colour: tuple[float, float, float] | None = None):
    """-> (network image (H, W, 3) float32, 2 x 3 affine original -> network pixels). ``rng=None``: no
    augmentation (validation). ``colour``: this (gain, bias, saturation) instead of a random jitter (the
    scene's own colour augmentation of the epoch, applied to its Gaussians too)."""
    from ..images import read_rgb

    rgb = read_rgb(view.image_path)
    A = augment_affine(cfg, (rgb.shape[1], rgb.shape[0]), net_wh, rng)
    img = warp_image(rgb, A, net_wh)
    if rng is not None and colour is None and cfg.colour_jitter > 0:
        colour = draw_colour(cfg.colour_jitter, rng)  # this view's own jitter
    if rng is not None and colour is not None:
        img = apply_colour(img, colour)
    return img, A


def epoch_batches(cfg: TrainConfig, scene_sizes: list[int], epoch: int, rank: int, world: int,
                  this_rank: bool = True) -> list[list[int]]:
    """The epoch's steps, each a list of indices into the flat (scene, view) list from one scene (a step shares
    one scene encoding), seeded per run and epoch.

    One scene: torch's DistributedSampler order, this rank's share cut into ``batch_size`` pieces. Several
    scenes: each scene's views shuffled and cut into ``batch_size`` pieces (so every view is used each epoch, in
    full batches but for one per scene), the pieces shuffled, rank r taking pieces r, r + N, ...
    ``this_rank=False``: every rank's pieces (to count them).
    """
    bs = cfg.batch_size
    if len(scene_sizes) == 1:
        from torch.utils.data import DistributedSampler

        sampler = DistributedSampler(range(scene_sizes[0]), num_replicas=world, rank=rank, shuffle=True,
                                     seed=cfg.seed, drop_last=False)
        sampler.set_epoch(epoch)
        order = list(sampler)
        return [order[i:i + bs] for i in range(0, len(order), bs)]
    rng = rng_for(cfg.seed, epoch, 11)
    first = np.cumsum([0] + list(scene_sizes))
    pieces = []
    for si in range(len(scene_sizes)):
        idx = first[si] + rng.permutation(first[si + 1] - first[si])
        pieces += [[int(i) for i in idx[j:j + bs]] for j in range(0, len(idx), bs)]
    pieces = [pieces[i] for i in rng.permutation(len(pieces))]
    return pieces[rank::world] if this_rank else pieces
