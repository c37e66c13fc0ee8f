"""Handheld camera paths through a synthetic scene, as cam_from_world (3, 4) matrices.

A path is a smooth closed spline (room: through free waypoints; object: an orbit whose radius and
height wander), sampled at equal arc length. The camera looks at a smoothly moving target on the scene's
surfaces; on top come a slow positional wobble, per-frame shake (~0.5 cm, ~0.6 deg) and a small roll. Every
pose is checked: the centre must be free space and the frustum's sample rays must travel at least
``near`` before hitting a solid (never a face full of wall, never inside furniture).
"""
from __future__ import annotations

import numpy as np

from .scenes import SynthScene


def catmull_rom_closed(P_K3: np.ndarray, samples: int) -> np.ndarray:
    """Closed uniform Catmull-Rom spline through the K control points, ``samples`` points."""
    K = len(P_K3)
    s = np.arange(samples) * K / samples
    i = np.floor(s).astype(int)
    u = (s - i)[:, None]
    p0, p1, p2, p3 = (P_K3[(i + k) % K] for k in (-1, 0, 1, 2))
    return 0.5 * ((2 * p1) + (-p0 + p2) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u ** 2
                  + (-p0 + 3 * p1 - 3 * p2 + p3) * u ** 3)


def _axis_angle(v_3) -> np.ndarray:
    th = np.linalg.norm(v_3)
    if th < 1e-12:
        return np.eye(3)
    k = v_3 / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def look_at(centre, target, roll: float = 0.0, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """cam_from_world rotation of a camera at ``centre`` looking at ``target``, world ``up`` (default z) up in
    the image (COLMAP axes: x right, y down, z forward), rolled by ``roll`` radians about the optical axis."""
    f = np.asarray(target, float) - np.asarray(centre, float)
    f /= np.linalg.norm(f)
    right = np.cross(f, np.asarray(up, float))
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    R_cw = np.stack([right, down, f])  # rows: camera axes in world
    return _axis_angle(np.array([0.0, 0.0, roll])) @ R_cw


def _equal_arc(points_M3: np.ndarray, n: int, phase: float) -> np.ndarray:
    """Indices-free resampling of a closed polyline at n equal arc-length steps, starting at ``phase``."""
    closed = np.concatenate([points_M3, points_M3[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    cum = np.concatenate([[0], np.cumsum(seg)])
    want = (phase + np.arange(n) / n) % 1.0 * cum[-1]
    return np.stack([np.interp(want, cum, closed[:, k]) for k in range(3)], 1), cum[-1]


def _wobble(rng, n: int, amp: float, dims: int = 3) -> np.ndarray:
    """Slow smooth noise (n, dims): a few random sinusoids along the path."""
    t = np.arange(n) / max(n, 1)
    out = np.zeros((n, dims))
    for _ in range(3):
        f, ph, a = rng.uniform(1, 6, dims), rng.uniform(0, 2 * np.pi, dims), rng.normal(0, amp, dims)
        out += a * np.sin(2 * np.pi * f * t[:, None] + ph)
    return out


def _frustum_clear(scene: SynthScene, R_cw, C, K_inv, size, near: float) -> bool:
    w, h = size
    us, vs = np.meshgrid(np.linspace(0, w, 5), np.linspace(0, h, 5))
    pix = np.stack([us.ravel(), vs.ravel(), np.ones(us.size)], 1)
    rays_c = pix @ K_inv.T
    rays_c /= np.linalg.norm(rays_c, axis=1, keepdims=True)
    dist = scene.raycast(np.repeat(C[None], len(rays_c), 0), rays_c @ R_cw)
    return bool(np.all(dist * rays_c[:, 2] >= near))


def _finish(rng, scene, centres_N3, targets_N3, K, size, near, max_pitch_deg=40.0, shake_deg=0.6, roll_deg=2.0):
    """Shake and roll the smooth poses, check them; None if one fails. The optical axis is kept within
    ``max_pitch_deg`` of the horizon (people film what is in front of them, not the ceiling)."""
    n = len(centres_N3)
    K_inv = np.linalg.inv(K)
    centres = centres_N3 + _wobble(rng, n, 0.02) + rng.normal(0, 0.005, (n, 3))
    v = targets_N3 - centres
    flat = np.linalg.norm(v[:, :2], axis=1)
    limit = np.tan(np.deg2rad(max_pitch_deg)) * flat
    targets_N3 = np.concatenate([targets_N3[:, :2], (centres[:, 2] + np.clip(v[:, 2], -limit, limit))[:, None]], 1)
    rolls = np.deg2rad(rng.normal(0, roll_deg) + _wobble(rng, n, roll_deg / 2, 1)[:, 0])
    poses = []
    for C, T, roll in zip(centres, targets_N3, rolls):
        R = _axis_angle(np.deg2rad(rng.normal(0, shake_deg, 3))) @ look_at(C, T, roll)
        if not scene.free(C[None])[0] or not _frustum_clear(scene, R, C, K_inv, size, near):
            return None
        poses.append(np.concatenate([R, (-R @ C)[:, None]], 1))
    return np.stack(poses)


def catmull_rom_open(P_K3: np.ndarray, samples: int) -> np.ndarray:
    """Open Catmull-Rom spline through the K control points (end points repeated), ``samples`` points."""
    P = np.concatenate([P_K3[:1], P_K3, P_K3[-1:]])
    K = len(P_K3) - 1
    s = np.linspace(0, K, samples, endpoint=False)
    i = np.floor(s).astype(int) + 1
    u = (s - i + 1)[:, None]
    p0, p1, p2, p3 = P[i - 1], P[i], P[i + 1], P[np.minimum(i + 2, len(P) - 1)]
    return 0.5 * ((2 * p1) + (-p0 + p2) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u ** 2
                  + (-p0 + 3 * p1 - 3 * p2 + p3) * u ** 3)


def _walk_waypoints(rng, scene: SynthScene, k: int, zrange) -> np.ndarray | None:
    """k waypoints of a walk: free points 0.8-1.8 m apart, straight free segments, turns under ~100 deg."""
    W, D, _ = scene.info["room_size"]
    cand = np.stack([rng.uniform(0, W, 400), rng.uniform(0, D, 400), rng.uniform(*zrange, 400)], 1)
    cand = cand[scene.free(cand)]
    if len(cand) == 0:
        return None
    way = [cand[0]]
    heading = None
    for _ in range(k - 1):
        v = cand - way[-1]
        dist = np.linalg.norm(v[:, :2], axis=1)
        ok = (dist > 0.8) & (dist < 1.8)
        if heading is not None:
            ok &= (v[:, :2] @ heading) > -0.15 * dist
        ok &= np.array([all(np.linalg.norm(c[:2] - w[:2]) > 0.6 for w in way) for c in cand])
        idx = np.flatnonzero(ok)
        rng.shuffle(idx)
        for j in idx[:40]:
            seg = way[-1] + np.linspace(0, 1, 12)[:, None] * v[j]
            if scene.free(seg).all():
                heading = v[j, :2] / dist[j]
                way.append(cand[j])
                break
        else:
            break
    return np.array(way) if len(way) >= 3 else None


def room_path(rng, scene: SynthScene, n: int, K: np.ndarray, size, tries: int = 300) -> tuple[np.ndarray, dict]:
    """n poses on a walk through the room's free space, looking at its walls and furniture."""
    W, D, H = scene.info["room_size"]
    for attempt in range(tries):
        way = _walk_waypoints(rng, scene, int(rng.integers(4, 8)), (1.1, min(1.8, H - 0.4)))
        if way is None:
            continue
        dense = catmull_rom_open(way, 60 * len(way))
        if not scene.free(dense).all():
            continue
        tgt = []
        for w in way:  # a surface point 1.5-6 m away, not straight up or down
            v = scene.targets - w
            dist = np.linalg.norm(v, axis=1)
            ok = (dist > 1.5) & (dist < 6.0) & (np.abs(v[:, 2]) < 0.6 * dist)
            if not ok.any():
                break
            tgt.append(scene.targets[rng.choice(np.flatnonzero(ok))])
        if len(tgt) < len(way):
            continue
        centres, length = _equal_arc_open(dense, n)
        targets, _ = _equal_arc_open(catmull_rom_open(np.array(tgt), 60 * len(way)), n)
        poses = _finish(rng, scene, centres, targets, K, size, near=0.7)
        if poses is not None:
            return poses, {"type": "walk", "waypoints": way.tolist(), "length": float(length), "attempts": attempt + 1}
    raise RuntimeError(f"no valid camera path in the room after {tries} attempts")


def _equal_arc_open(points_M3: np.ndarray, n: int):
    seg = np.linalg.norm(np.diff(points_M3, axis=0), axis=1)
    cum = np.concatenate([[0], np.cumsum(seg)])
    want = np.linspace(0, cum[-1], n)
    return np.stack([np.interp(want, cum, points_M3[:, k]) for k in range(3)], 1), cum[-1]


def orbit_path(rng, scene: SynthScene, n: int, K: np.ndarray, size, radius: float | None = None,
               tries: int = 200) -> tuple[np.ndarray, dict]:
    """n poses on an orbit around the object whose radius and height wander, looking near its centre;
    ``radius`` fixes the mean orbit radius (else 2.2-3.2 object radii)."""
    rad, c = scene.info["object_radius"], scene.centre
    for attempt in range(tries):
        r0 = radius if radius is not None else rad * rng.uniform(2.2, 3.2)
        h0 = c[2] + rad * rng.uniform(0.0, 1.5)
        sweep = rng.uniform(0.75, 1.0) * 2 * np.pi * rng.choice([-1, 1])
        start = rng.uniform(0, 2 * np.pi)
        t = np.arange(n) / n
        th = start + sweep * t
        r = r0 * (1 + _wobble(rng, n, 0.06, 1)[:, 0])
        z = np.maximum(h0 + _wobble(rng, n, 0.25 * rad, 1)[:, 0], 0.15)
        centres = np.stack([c[0] + r * np.cos(th), c[1] + r * np.sin(th), z], 1)
        targets = c + _wobble(rng, n, 0.12 * rad)
        poses = _finish(rng, scene, centres, targets, K, size, near=0.3 * rad, max_pitch_deg=50.0)
        if poses is not None:
            return poses, {"type": "orbit", "radius": float(r0), "height": float(h0), "sweep_rad": float(sweep),
                           "start_rad": float(start), "attempts": attempt + 1}
    raise RuntimeError(f"no valid orbit after {tries} attempts")
