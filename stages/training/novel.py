"""Training views where no photo was taken: virtual cameras off the mapping path, rendered from the 3DGS.

Two kinds of virtual camera, half each, both built in a photo's own camera axes (nothing assumes the world frame's
up or its units; distances are shares of the scene's median depth ``d``):

- *moved*: a random photo's camera moved by up to ``novel_shift`` x d sideways and half that up or down, forward
  or back along its optical axis (forward up to twice as far), turned by up to ``novel_turn`` degrees in yaw, pitch
  and roll;
- *aimed*: a surface point that a random photo sees at a random pixel, looked at from a new place: the photo's ray
  to it turned about the point by up to ``novel_orbit`` degrees, at 0.5-1.2 times the photo's distance to it
  (close-ups of surfaces the photos saw from afar, and headings they never had), the photo's up kept, a random
  roll of up to ``novel_turn`` degrees.

The focal length is scaled by a zoom in [1 / novel_zoom, novel_zoom]. A view is rendered (RGB and expected
z-depth, the project's rasterizer) and kept when most of it shows the scene (alpha > 0.5 on ``MIN_COVER`` of the
pixels), nothing is closer than ``MIN_NEAR`` x d (not inside or against a surface) and, for an aimed view, its
centre pixel sees the aimed point (nothing in between). Its ground truth is exact: the pose it was rendered at and
its rendered depth.

The views are written once into the run (``RUN/cache/novel/<scene>/``: PNG, .npy and ``views.json``) and drawn
into the batches like photos: an epoch sees every photo and every virtual view. Everything is seeded by the
run's seed and the scene's index, so a resumed run finds the same views.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from ..synthlib.paths import _axis_angle, look_at

MIN_COVER = 0.85  # share of pixels with alpha > 0.5
MIN_NEAR = 0.15   # the 2nd percentile of the depth, as a share of the scene's median depth
TRIES = 20        # poses tried per kept view


def perturb_pose(cam_from_world: np.ndarray, rng: np.random.Generator, depth: float, shift: float, turn: float,
                 ) -> np.ndarray:
    """A (3, 4) cam_from_world moved from the given one in its camera axes (x right, y down, z forward)."""
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    C = -R.T @ t
    off_cam = np.array([rng.uniform(-1, 1), rng.uniform(-0.5, 0.5), rng.uniform(-1, 2)]) * shift * depth
    C_new = C + R.T @ off_cam
    roll, pitch, yaw = (math.radians(rng.uniform(-turn, turn)) for _ in range(3))
    R_new = _axis_angle([0, 0, roll]) @ _axis_angle([pitch, 0, 0]) @ _axis_angle([0, -yaw, 0]) @ R  # camera axes
    return np.concatenate([R_new, (-R_new @ C_new)[:, None]], 1)


def aim_pose(cam_from_world: np.ndarray, K: np.ndarray, depth_HW: np.ndarray, rng: np.random.Generator,
             orbit: float, turn: float) -> tuple[np.ndarray, float] | None:
    """(cam_from_world, distance to the aimed point) of a camera looking at the surface point that a random pixel of
    the photo (pose, K, depth) sees, from its ray turned about the point; None where the pixel saw nothing."""
    H, W = depth_HW.shape
    u, v = int(rng.integers(W // 8, W - W // 8)), int(rng.integers(H // 8, H - H // 8))
    z = float(depth_HW[v, u])
    if z <= 0:
        return None
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    C = -R.T @ t
    ray_c = np.linalg.solve(K, [u + 0.5, v + 0.5, 1.0])
    X = C + R.T @ (ray_c * z)  # the surface point (z is camera-z depth)
    back = (C - X) / np.linalg.norm(C - X)
    axis = np.cross(back, R.T @ rng.normal(size=3))  # a random axis across the ray
    axis /= np.linalg.norm(axis)
    Rot = _axis_angle(axis * math.radians(rng.uniform(0, orbit)))
    r = np.linalg.norm(C - X) * rng.uniform(0.5, 1.2)
    C_new = X + Rot @ back * r
    up = -R[1]  # the photo's up, in the world
    if np.linalg.norm(np.cross(X - C_new, up)) < 1e-6 * r:
        return None
    R_new = look_at(C_new, X, math.radians(rng.uniform(-turn, turn)), up=up)
    return np.concatenate([R_new, (-R_new @ C_new)[:, None]], 1), float(r)


def zoomed_camera(camera, zoom: float):
    """The PINHOLE camera of ``camera``'s pinhole part with its focal lengths multiplied by ``zoom``."""
    from ..geometry import make_camera, pinhole_intrinsics

    K, _ = pinhole_intrinsics(camera)
    return make_camera("PINHOLE", camera.width, camera.height, [K[0, 0] * zoom, K[1, 1] * zoom, K[0, 2], K[1, 2]])


def scene_depth(depths: list[np.ndarray]) -> float:
    """The median over views of each view's median positive depth (the scene's typical viewing distance)."""
    meds = [float(np.median(d[d > 0])) for d in depths if (d > 0).any()]
    return float(np.median(meds)) if meds else 1.0


def settings(cfg) -> dict:
    """What decides a scene's virtual views (a cache made under other settings is made again)."""
    return {"ratio": cfg.novel_ratio, "shift": cfg.novel_shift, "turn": cfg.novel_turn, "orbit": cfg.novel_orbit,
            "zoom": cfg.novel_zoom, "seed": cfg.seed, "min_cover": MIN_COVER, "min_near": MIN_NEAR}


def count(cfg, n_photos: int) -> int:
    return int(round(cfg.novel_ratio * n_photos))


def novel_views(cfg, s, si: int, folder: Path, depth_of, log=lambda m: None) -> list:
    """The scene's virtual training views (``View`` objects with their rendered image and depth), made and cached
    in ``folder`` on the first call; ``depth_of(view)`` gives a photo's depth map."""
    from ..artifacts import atomic_path
    from ..geometry import camera_to_text, pinhole_intrinsics
    from ..raster import render
    from ..raster.views import write_depth, write_image
    from .data import rng_for

    n = count(cfg, len(s.data.train))
    manifest = folder / "views.json"
    want = settings(cfg)
    if manifest.is_file():
        m = json.loads(manifest.read_text())
        if m.get("settings") == want and m.get("scene") == s.data.name:
            return _views(folder, m["views"])
    if n == 0:
        return []
    t0 = time.monotonic()
    photos = s.data.train
    depth = scene_depth([depth_of(v) for v in photos])
    rng = rng_for(cfg.seed, si, 23)
    out, tried = [], 0
    while len(out) < n and tried < TRIES * n:
        tried += 1
        base = photos[int(rng.integers(len(photos)))]
        kind, aimed = "aimed" if rng.uniform() < 0.5 else "moved", None
        if kind == "aimed":
            K, _ = pinhole_intrinsics(base.camera)
            aimed = aim_pose(base.cam_from_world, K, depth_of(base), rng, cfg.novel_orbit, cfg.novel_turn)
            if aimed is None:
                continue
            P = aimed[0]
        else:
            P = perturb_pose(base.cam_from_world, rng, depth, cfg.novel_shift, cfg.novel_turn)
        cam = zoomed_camera(base.camera, math.exp(rng.uniform(-1, 1) * math.log(cfg.novel_zoom)))
        r = render(s.full, cam, P)
        d = r.depth_HW
        if (r.alpha_HW > 0.5).mean() < MIN_COVER or np.percentile(d[d > 0], 2) < MIN_NEAR * depth:
            continue
        if aimed is not None:  # the aimed point must be what the centre pixel sees
            Kn, _ = pinhole_intrinsics(cam)
            cu, cv = int(Kn[0, 2]), int(Kn[1, 2])
            zc = float(d[min(cv, d.shape[0] - 1), min(cu, d.shape[1] - 1)])
            if abs(zc - aimed[1]) > 0.1 * aimed[1]:
                continue
        name = f"novel_{len(out):04d}.png"
        write_image(folder / name, r.rgb_HW3)
        write_depth((folder / name).with_suffix(".npy"), d.astype(np.float32))
        out.append({"name": name, "kind": kind, "camera": camera_to_text(cam), "cam_from_world": P.tolist(),
                    "base": base.name})
    with atomic_path(manifest) as tmp:
        tmp.write_text(json.dumps({"scene": s.data.name, "settings": want, "median_depth": depth, "tried": tried,
                                   "views": out}, indent=1) + "\n")
    log(f"{s.data.name}: rendered {len(out)} virtual training views off the mapping path ({tried} poses tried, "
        f"{time.monotonic() - t0:.1f} s)")
    return _views(folder, out)


def _views(folder: Path, rows: list[dict]) -> list:
    from ..datasets.views import View
    from ..geometry import parse_camera

    return [View(v["name"], folder / v["name"], parse_camera(v["camera"]), np.asarray(v["cam_from_world"]),
                 (folder / v["name"]).with_suffix(".npy")) for v in rows]
