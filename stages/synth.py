"""``synth``: deterministic synthetic posed scenes that look like trained 3DGS output.

A scene is a furnished box ``room`` or a textured ``object`` (primitives on a ground disk under a dome),
covered with flat, surface-aligned Gaussians (log-normal sizes matched to the sampling spacing so the
surfaces render closed; 85 % with opacity >= 0.9; 1-3 % faint floaters; SH degree 3 with mild view
dependence) coloured by procedural textures drawn per surface and per seed. Cameras follow handheld paths
(room: a walk through free space; object: a wandering orbit); test views lie on a different path than
train views. Layout of ``OUT_DIR``::

    scene.ply                       INRIA PLY (raw values)
    images/train/000.png ...        8-bit renders of the train views (images/test/ for the test views)
    depth/train/000.npy ...         float32 (H, W) expected camera-z depth sum(w z) / sum(w) of the train
                                    views, in scene units, 0 where nothing was hit (no test depth: render
                                    it from scene.ply at the gt_test pose if needed)
    sparse/0, sparse_test/0         COLMAP binary models (cameras, images with cam_from_world, points3D
                                    with tracks from depth-checked projections of opaque Gaussians)
    gt_train.txt, gt_test.txt       hloc poses ``name qw qx qy qz tx ty tz`` (cam_from_world)
    queries_with_intrinsics.txt     hloc queries ``name PINHOLE W H fx fy cx cy`` for the test views
    synth.json                      seed, kind, config, counts, camera, path and layout description

Same config -> byte-identical scene.ply and identical poses and images (on the same machine).
"""
from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import InputError

KINDS = ("room", "object")
KIND_CODE = {"room": 1, "object": 2}
OUTPUTS = ("scene.ply", "images", "depth", "sparse", "sparse_test", "gt_train.txt", "gt_test.txt",
           "queries_with_intrinsics.txt", "synth.json")


@dataclass(frozen=True)
class SynthConfig:
    kind: str = "room"
    seed: int = 0
    num_gaussians: int = 200_000
    num_train: int = 60
    num_test: int = 20
    width: int = 640
    height: int = 480
    focal: float = 525.0
    sh_degree: int = 3
    opaque_fraction: float = 0.85
    floater_fraction: float = 0.02
    max_track_points: int = 5000

    def camera(self):
        from .geometry import make_camera

        return make_camera("PINHOLE", self.width, self.height,
                           [self.focal, self.focal, self.width / 2.0, self.height / 2.0])

    def check(self) -> "SynthConfig":
        if self.kind not in KINDS:
            raise InputError(f"unknown scene kind {self.kind!r}; choose one of {', '.join(KINDS)}")
        if self.num_gaussians < 500:
            raise InputError(f"--gaussians {self.num_gaussians} is too few (at least 500)")
        if self.num_train < 1 or self.num_test < 1:
            raise InputError(f"need at least one train and one test view, got {self.num_train} and {self.num_test}")
        if self.sh_degree not in (1, 2, 3):
            raise InputError(f"SH degree {self.sh_degree} not supported; choose 1, 2 or 3")
        if not 0.0 <= self.floater_fraction <= 0.1 or not 0.0 < self.opaque_fraction <= 1.0 - self.floater_fraction:
            raise InputError("opacity fractions out of range (floaters 0-0.1, opaque up to 1 - floaters)")
        if self.seed < 0:
            raise InputError(f"--seed {self.seed} must be >= 0")
        return self


PRESETS = {
    "default": SynthConfig(),
    # unit tests: a few thousand Gaussians, 160x120 (f scaled by 1/4), 4 train + 2 test views; < 5 s
    "tiny": SynthConfig(num_gaussians=4000, num_train=4, num_test=2, width=160, height=120, focal=131.25,
                        max_track_points=2000),
}


def preset(name: str, **overrides) -> SynthConfig:
    if name not in PRESETS:
        raise InputError(f"unknown synth preset {name!r}; choose one of {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides).check()


def build(cfg: SynthConfig):
    """The scene and the train/test poses ((N, 3, 4) cam_from_world) of a config, without writing."""
    from .synthlib.paths import orbit_path, room_path
    from .synthlib.scenes import build_object, build_room

    cfg.check()
    scene_ss, train_ss, test_ss = np.random.SeedSequence([cfg.seed, KIND_CODE[cfg.kind]]).spawn(3)
    K = np.asarray(cfg.camera().calibration_matrix(), float)
    size = (cfg.width, cfg.height)
    if cfg.kind == "room":
        scene = build_room(np.random.default_rng(scene_ss), cfg.num_gaussians, cfg.sh_degree,
                           floater_fraction=cfg.floater_fraction, opaque_fraction=cfg.opaque_fraction)
        train, train_info = room_path(np.random.default_rng(train_ss), scene, cfg.num_train, K, size)
        test, test_info = room_path(np.random.default_rng(test_ss), scene, cfg.num_test, K, size)
    else:
        scene = build_object(np.random.default_rng(scene_ss), cfg.num_gaussians, cfg.sh_degree,
                             floater_fraction=cfg.floater_fraction, opaque_fraction=cfg.opaque_fraction)
        train, train_info = orbit_path(np.random.default_rng(train_ss), scene, cfg.num_train, K, size)
        rng = np.random.default_rng(test_ss)  # the test orbit: 20-25 % nearer or farther than the train orbit
        r0 = train_info["radius"] * float(rng.choice([0.8, 1.25]))
        test, test_info = orbit_path(rng, scene, cfg.num_test, K, size, radius=r0)
    return scene, (train, train_info), (test, test_info)


def _names(split: str, n: int) -> list[str]:
    return [f"{split}/{i:03d}.png" for i in range(n)]


def _prepare_output(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("exists and is not a folder", out_dir)
    if out_dir.is_dir() and any(out_dir.iterdir()):
        if not overwrite:
            raise InputError("folder is not empty; use --overwrite to replace a synthetic scene there", out_dir)
        for name in OUTPUTS:  # remove only what synth writes
            p = out_dir / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    out_dir.mkdir(parents=True, exist_ok=True)


def _reconstruction(cfg: SynthConfig, names: list[str], poses_N34: np.ndarray, depths: list[np.ndarray],
                    alphas: list[np.ndarray], g, rng: np.random.Generator):
    """A COLMAP model of the views: one camera, the posed images, and points3D (opaque Gaussians seen,
    by the rendered depth, in >= 2 views) with their 2D observations as keypoints."""
    import pycolmap

    from .geometry import rigid_from_matrix

    cam = cfg.camera()
    cam.camera_id = 1
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cam)
    K = np.asarray(cam.calibration_matrix(), float)
    opaque = np.flatnonzero(g.opacities_N >= 0.9)
    pick = np.sort(rng.choice(opaque, min(cfg.max_track_points, len(opaque)), replace=False))
    X = g.means_N3[pick].astype(np.float64)
    size = g.scales_N3[pick].max(axis=1).astype(np.float64)
    obs = []  # per view: (point rows, uv)
    for P, depth, alpha in zip(poses_N34, depths, alphas):
        Xc = X @ P[:, :3].T + P[:, 3]
        z = Xc[:, 2]
        uv = (Xc @ K.T)[:, :2] / np.where(z > 1e-6, z, 1.0)[:, None]
        ok = (z > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] < cfg.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cfg.height)
        idx = np.flatnonzero(ok)
        px = np.floor(uv[idx]).astype(int)
        dz = depth[px[:, 1], px[:, 0]]
        tol = np.maximum(0.05 * z[idx], 1.5 * size[idx])  # the rendered depth is an average over splats
        vis = (alpha[px[:, 1], px[:, 0]] > 0.5) & (np.abs(dz - z[idx]) < tol)
        obs.append((idx[vis], uv[idx[vis]]))
    count = np.zeros(len(X), int)
    for rows, _ in obs:
        count[rows] += 1
    keep = count >= min(2, len(names))
    tracks = {int(j): pycolmap.Track() for j in np.flatnonzero(keep)}
    for image_id, (name, P, (rows, uv)) in enumerate(zip(names, poses_N34, obs), start=1):
        sel = keep[rows]
        rows, uv = rows[sel], uv[sel]
        im = pycolmap.Image(name=name, keypoints=uv.astype(np.float64), camera_id=1, image_id=image_id)
        rec.add_image_with_trivial_frame(im, rigid_from_matrix(P))
        for k, j in enumerate(rows):
            tracks[int(j)].add_element(image_id, k)
    colors = np.round(np.clip(g.colors_dc_N3[pick], 0, 1) * 255).astype(np.uint8)
    for j, track in tracks.items():
        rec.add_point3D(X[j], track, colors[j])
    return rec


def run(cfg: SynthConfig, out_dir: str | Path, overwrite: bool = False,
        progress: Callable[[int, int], None] | None = None) -> Path:
    """Build the scene of ``cfg``, render its views and write everything to ``out_dir``; returns it."""
    from . import __version__
    from .artifacts.atomic import atomic_path
    from .gaussians import write_ply
    from .geometry import camera_to_text, rigid_from_matrix, write_poses, write_queries
    from .raster import render
    from .raster.views import write_depth, write_image

    cfg.check()
    out_dir = Path(out_dir)
    _prepare_output(out_dir, overwrite)
    t0 = time.perf_counter()
    scene, (train, train_info), (test, test_info) = build(cfg)
    g = scene.gaussians
    t_build = time.perf_counter() - t0
    write_ply(out_dir / "scene.ply", g)

    cam = cfg.camera()
    splits = {"train": train, "test": test}
    total, done = len(train) + len(test), 0
    rendered = {}
    t1 = time.perf_counter()
    for split, poses in splits.items():
        depths, alphas = [], []
        for name, P in zip(_names(split, len(poses)), poses):
            out = render(g, cam, P)
            write_image(out_dir / "images" / name, out.rgb_HW3)
            if split == "train":  # test depth is not written: render it from scene.ply when needed
                write_depth((out_dir / "depth" / name).with_suffix(".npy"), out.depth_HW)
            depths.append(out.depth_HW)
            alphas.append(out.alpha_HW)
            done += 1
            if progress:
                progress(done, total)
        rendered[split] = (depths, alphas)
    t_render = time.perf_counter() - t1

    track_rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, KIND_CODE[cfg.kind], 7]))
    models = {}
    for split, sub in (("train", "sparse/0"), ("test", "sparse_test/0")):
        names = _names(split, len(splits[split]))
        rec = _reconstruction(cfg, names, splits[split], *rendered[split], g, track_rng)
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
        rec.write(str(out_dir / sub))
        models[split] = {"path": sub, "num_points3D": rec.num_points3D(),
                         "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0}
        write_poses(out_dir / f"gt_{split}.txt", {n: rigid_from_matrix(P) for n, P in zip(names, splits[split])})
    write_queries(out_dir / "queries_with_intrinsics.txt", {n: cam for n in _names("test", len(test))})

    sc = np.sort(g.scales_N3, axis=1)
    meta = {
        "format": "gsvisloc_synth", "schema_version": 1, "gsvisloc_version": __version__,
        "kind": cfg.kind, "seed": cfg.seed, "config": asdict(cfg), "camera": camera_to_text(cam),
        "counts": {"gaussians": len(g), "opaque_ge_0.9": int((g.opacities_N >= 0.9).sum()),
                   "floaters": scene.info["num_floaters"], "train_views": len(train), "test_views": len(test)},
        "stats": {"opaque_fraction": float((g.opacities_N >= 0.9).mean()),
                  "median_flatness_min_over_max_scale": float(np.median(sc[:, 0] / sc[:, 2])),
                  "scale_percentiles_5_50_95": np.percentile(sc[:, 2], [5, 50, 95]).tolist(),
                  "sh_degree": cfg.sh_degree},
        "paths": {"train": train_info, "test": test_info},
        "models": models,
        "depth": {"format": "npy float32 (H, W)", "value": "expected camera-z depth sum(w z) / sum(w) in scene "
                  "units; 0 where nothing was hit", "views": ["train"]},
        "pose_convention": "cam_from_world, X_cam = R X_world + t; text files qw qx qy qz tx ty tz",
        "world": "z up, scene units are metres",
        "layout": {k: v for k, v in scene.info.items() if k != "num_floaters"},
        "seconds": {"build": round(t_build, 3), "render": round(t_render, 3),
                    "total": round(time.perf_counter() - t0, 3)},
    }
    with atomic_path(out_dir / "synth.json") as tmp:
        tmp.write_text(json.dumps(meta, indent=2) + "\n")
    return out_dir


def summary(out_dir: str | Path) -> dict:
    """What ``synth.json`` of ``out_dir`` says (for the CLI's --json and table)."""
    path = Path(out_dir) / "synth.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read synth summary ({e})", path) from None
