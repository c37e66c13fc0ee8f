"""Synthetic scene layouts: a furnished box room, or a textured object on a ground plane under a dome.

Each builder returns a :class:`SynthScene`: the Gaussians plus what camera paths need (where a camera may
stand, an analytic ray cast against the solids to keep the near plane clear, points worth looking at).
Budget: every surface of a region is sampled at the same spacing d = sqrt(area / share of the budget).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..gaussians.model import Gaussians
from .shapes import Box, Cylinder, Samples, Sphere, ray_aabb, ray_exit_aabb, sample_disk, sample_rect, sample_sphere
from .furniture import CAMERA_CLEARANCE, room_furniture
from .splats import assemble, floater_splats, near_surface_points, surface_splats
from .textures import palette, random_texture, with_decals

FLOOR = ["wood", "bricks", "checker", "marble", "cells", "fbm", "plaid", "stripes"]
WALL_CLEARANCE = 0.5  # m between a camera centre and a wall
WALL = ["plain", "plain", "stripes", "bricks", "fbm", "gradient", "dots", "plaid", "marble", "cells", "blobs"]


@dataclass
class Surface:
    name: str
    sample: Callable[[np.random.Generator, float], Samples]  # (rng, spacing) -> samples
    area: float
    texture: Callable
    family: str
    gloss: float
    region: str = "main"
    desat: float = 0.0  # mix towards grey: large surfaces of real scenes are rarely saturated
    spacing: float = 0.0  # set when sampled


@dataclass
class SynthScene:
    kind: str
    gaussians: Gaussians
    free: Callable[[np.ndarray], np.ndarray]  # camera centres (N, 3) -> allowed (N,)
    raycast: Callable[[np.ndarray, np.ndarray], np.ndarray]  # origins, unit dirs -> first-hit distance
    targets: np.ndarray  # (M, 3) points a camera may look at
    centre: np.ndarray
    info: dict = field(default_factory=dict)


def _gloss(rng) -> float:
    return float(rng.choice([0.0, 0.02, 0.05, 0.1, 0.2], p=[0.3, 0.3, 0.2, 0.15, 0.05]))


def _solid_surfaces(rng, name: str, solid, family: str | None = None) -> Surface:
    fam, tex = random_texture(rng, family)
    lo, hi = solid.aabb()
    ext = hi - lo
    if isinstance(solid, Box):
        h = solid.half
        area = 8 * (h[0] * h[1] + h[1] * h[2] + h[0] * h[2])
    elif isinstance(solid, Cylinder):
        area = 2 * np.pi * solid.radius * solid.height + np.pi * solid.radius ** 2 * sum(solid.caps)
    else:
        area = 4 * np.pi * solid.radius ** 2
    del ext
    return Surface(name, solid.sample, float(area), tex, fam, _gloss(rng))


def _texture_detail(rng, s: Surface, d: float) -> float:
    """Mean colour change over one spacing ``d`` on the surface (0 for a flat colour)."""
    smp = s.sample(rng, max(d * 3.0, np.sqrt(s.area / 3000.0)))
    uv = smp.uv_N2
    if len(uv) == 0:
        return 0.0
    c = s.texture(uv)
    dx = np.linalg.norm(s.texture(uv + [d, 0.0]) - c, axis=1)
    dy = np.linalg.norm(s.texture(uv + [0.0, d]) - c, axis=1)
    return float(np.mean(dx + dy))


def _splat_surfaces(rng, surfaces: list[Surface], budgets: dict[str, int], solids, shade) -> tuple[list, dict]:
    """Sample each surface at its own spacing, drop samples buried in a solid, colour and splat.

    As in a trained scene, busy textures get more, smaller Gaussians and flat colours fewer, larger ones:
    a surface's density is proportional to 0.5 + its texture detail relative to the region's mean (times
    a small random factor); a region's spacings are scaled together to meet its budget. Buried or hidden
    samples make a region come out short: the spacing is then refined once by sqrt(count / budget)."""
    probe = np.random.default_rng(rng.integers(1 << 62))
    spacing, factor = {}, {}
    for region, n in budgets.items():
        members = [s for s in surfaces if s.region == region]
        d0 = float(np.sqrt(sum(s.area for s in members) / max(n, 1)))
        detail = np.array([_texture_detail(probe, s, d0) for s in members])
        rel = detail / max(detail.mean(), 1e-6)
        for s, r in zip(members, rel):
            # density ~ (0.5 + rel) -> spacing ~ 1 / sqrt(0.5 + rel)
            factor[s.name] = float(np.exp(rng.normal(0.0, 0.12)) / np.sqrt(0.5 + min(r, 2.5)))
        spacing[region] = float(np.sqrt(sum(s.area / factor[s.name] ** 2 for s in members) / max(n, 1)))
    jitter = factor

    def sample_all():
        out = []
        for s in surfaces:
            d = spacing[s.region] * jitter[s.name]
            smp = s.sample(rng, d)
            keep = np.ones(len(smp), bool)
            for solid in solids:
                keep &= ~solid.inside(smp.points_N3, margin=1e-3)
            out.append((s, d, smp.mask(keep)))
        return out

    sampled = sample_all()
    counts = {r: sum(len(smp) for s, _, smp in sampled if s.region == r) for r in budgets}
    if any(abs(counts[r] - n) > 0.03 * n for r, n in budgets.items() if n > 0):
        for r, n in budgets.items():
            if counts[r] > 0 and n > 0:
                spacing[r] *= float(np.sqrt(counts[r] / n))
        sampled = sample_all()
    for s, d, _ in sampled:
        s.spacing = d
    parts = []
    for s, d, smp in sampled:
        if len(smp) == 0:
            continue
        albedo = s.texture(smp.uv_N2)
        grey = albedo @ np.array([0.299, 0.587, 0.114])
        albedo = grey[:, None] + (albedo - grey[:, None]) * (1.0 - s.desat)
        rgb = np.clip(albedo * shade(smp.points_N3, smp.normals_N3)[:, None], 0.0, 1.0)
        parts.append(surface_splats(rng, smp, rgb, d, s.gloss))
    return parts, spacing


def _ray_solids(solids, origins, dirs) -> np.ndarray:
    t = np.full(len(origins), np.inf)
    for s in solids:
        if isinstance(s, Box):  # exact: the ray in the box frame against its local AABB
            t = np.minimum(t, ray_aabb(s.to_local(origins), dirs @ s.R, -s.half, s.half))
        else:  # cylinders and spheres: their AABB (conservative)
            lo, hi = s.aabb()
            t = np.minimum(t, ray_aabb(origins, dirs, lo, hi))
    return t


def build_room(rng: np.random.Generator, budget: int, sh_degree: int, floater_fraction: float = 0.02,
               opaque_fraction: float = 0.85) -> SynthScene:
    W, D, H = rng.uniform(4.5, 8.0), rng.uniform(4.0, 7.0), rng.uniform(2.5, 3.2)
    e = np.eye(3)
    surfaces = []
    fam, tex = random_texture(rng, str(rng.choice(FLOOR)))
    surfaces.append(Surface("floor", lambda r, d: sample_rect(r, (0, 0, 0), e[0], e[1], W, D, d), W * D, tex, fam, _gloss(rng)))
    fam, tex = random_texture(rng, str(rng.choice(["plain", "plain", "fbm", "checker", "bricks"])))
    tex = with_decals(rng, tex, (0, W, 0, D), int(rng.integers(0, 3)))
    surfaces.append(Surface("ceiling", lambda r, d: sample_rect(r, (0, 0, H), e[0], e[1], W, D, d, flip=True),
                            W * D, tex, fam, 0.0))
    walls = [("wall_y0", (0, 0, 0), e[0], W, True), ("wall_yD", (0, D, 0), e[0], W, False),
             ("wall_x0", (0, 0, 0), e[1], D, False), ("wall_xW", (W, 0, 0), e[1], D, True)]
    base_wall = random_texture(rng, str(rng.choice(WALL)))
    for name, origin, axis, length, flip in walls:
        fam, tex = base_wall if rng.random() < 0.5 else random_texture(rng, str(rng.choice(WALL)))
        n_decals = int(rng.integers(2, 6)) if fam == "plain" else int(rng.integers(1, 4))
        tex = with_decals(rng, tex, (0.1, length - 0.1, 0.4, H - 0.2), n_decals)
        surfaces.append(Surface(name, lambda r, d, o=origin, a=axis, L=length, f=flip:
                                sample_rect(r, o, a, e[2], L, H, d, flip=f), length * H, tex, fam, _gloss(rng)))
    for s_ in surfaces:
        s_.desat = float(rng.uniform(0.2, 0.6))
    items, footprints = room_furniture(rng, W, D)
    solids = []
    for name, parts in items:
        fam = None if rng.random() < 0.5 else str(rng.choice(["wood", "plain", "fbm", "stripes", "cells"]))
        shared = _solid_surfaces(rng, name, parts[0], fam)
        for j, solid in enumerate(parts):
            s = _solid_surfaces(rng, f"{name}_{j}", solid)
            if j == 0 or rng.random() < 0.85:  # parts of one piece mostly share a material
                s.texture, s.family, s.gloss = shared.texture, shared.family, shared.gloss
            s.desat = float(rng.uniform(0.0, 0.4))
            surfaces.append(s)
            solids.append(solid)

    lights = np.array([[rng.uniform(0.2, 0.8) * W, rng.uniform(0.2, 0.8) * D, H - 0.15]
                       for _ in range(int(rng.integers(1, 4)))])
    power = rng.uniform(0.5, 1.0, len(lights))
    ambient = rng.uniform(0.45, 0.6)

    def shade(p, n):
        out = np.full(len(p), ambient)
        for L, pw in zip(lights, power):
            v = L - p
            dist = np.linalg.norm(v, axis=1)
            out += pw * 0.8 * np.maximum((n * v).sum(1) / dist, 0) / (1 + (dist / 3.0) ** 2)
        planes = np.stack([p[:, 0], W - p[:, 0], p[:, 1], D - p[:, 1], p[:, 2], H - p[:, 2]], 1)
        second = np.sort(planes, axis=1)[:, 1]
        out *= 1 - 0.3 * np.exp(-second / 0.3)
        on_floor = p[:, 2] < 1e-3
        for lo, hi in footprints:
            dd = np.linalg.norm(np.maximum(np.maximum(lo - p[:, :2], p[:, :2] - hi), 0), axis=1)
            out = np.where(on_floor, out * (1 - 0.45 * np.exp(-dd / 0.12)), out)
        return out / (ambient + 0.5)

    n_float = int(round(floater_fraction * budget))
    parts, spacing = _splat_surfaces(rng, surfaces, {"main": budget - n_float}, solids, shade)

    def free(c):
        c = np.atleast_2d(c)
        m = WALL_CLEARANCE
        ok = (c[:, 0] > m) & (c[:, 0] < W - m) & (c[:, 1] > m) & (c[:, 1] < D - m)
        ok &= (c[:, 2] > 0.3) & (c[:, 2] < H - 0.3)
        for lo, hi in footprints:
            ok &= ~np.all((c[:, :2] > lo - CAMERA_CLEARANCE) & (c[:, :2] < hi + CAMERA_CLEARANCE), axis=1)
        return ok

    def sample_free(r, n):
        out = np.zeros((0, 3))
        while len(out) < n:
            c = r.uniform([0.1, 0.1, 0.1], [W - 0.1, D - 0.1, H - 0.1], (2 * n + 16, 3))
            ok = np.ones(len(c), bool)
            for s in solids:
                lo, hi = s.aabb()
                ok &= ~np.all((c > lo - 0.05) & (c < hi + 0.05), axis=1)
            out = np.concatenate([out, c[ok]])
        return out[:n]

    pal = np.concatenate([palette(rng, 4), [[0.5, 0.5, 0.5]]])
    n_near = int(0.7 * n_float)
    where = np.concatenate([near_surface_points(rng, parts, n_near, 0.02, 0.3), sample_free(rng, n_float - n_near)])
    parts.append(floater_splats(rng, where, spacing["main"], pal))
    g = assemble(rng, parts, sh_degree, opaque_fraction)

    def raycast(o, dvec):
        return np.minimum(ray_exit_aabb(o, dvec, np.zeros(3), np.array([W, D, H])), _ray_solids(solids, o, dvec))

    # look targets: surface points between knee and head height, half of them on furniture
    sel = (g.opacities_N >= 0.9) & (g.means_N3[:, 2] > 0.3) & (g.means_N3[:, 2] < H - 0.5)
    on_item = np.zeros(len(g), bool)
    for solid in solids:
        lo, hi = solid.aabb()
        on_item |= np.all((g.means_N3 > lo - 0.02) & (g.means_N3 < hi + 0.02), axis=1)
    targets = []
    for group in (sel & on_item, sel & ~on_item):
        idx = np.flatnonzero(group)
        targets.append(g.means_N3[rng.choice(idx, min(2000, len(idx)), replace=False)].astype(float))
    targets = np.concatenate(targets)
    info = {"room_size": [float(W), float(D), float(H)], "spacing": spacing,
            "surfaces": [{"name": s.name, "texture": s.family, "area": round(s.area, 4), "gloss": s.gloss,
                          "spacing": round(s.spacing, 5)} for s in surfaces],
            "furniture": [name for name, _ in items], "lights": lights.tolist(), "num_floaters": n_float}
    return SynthScene("room", g, free, raycast, targets, np.array([W / 2, D / 2, 1.2]), info)


def build_object(rng: np.random.Generator, budget: int, sh_degree: int, floater_fraction: float = 0.015,
                 opaque_fraction: float = 0.85) -> SynthScene:
    """3-6 primitives (boxes, spheres, cylinders) stacked on a ground disk, inside a textured dome."""
    solids, surfaces = [], []
    tops = [0.0]
    for k in range(int(rng.integers(3, 7))):
        kind = str(rng.choice(["box", "sphere", "cylinder"]))
        xy = rng.normal(0.0, 0.1, 2)
        z0 = float(rng.choice(tops)) if k else 0.0
        if kind == "box":
            h = rng.uniform(0.08, 0.3, 3)
            s = Box((xy[0], xy[1], z0 + h[2]), h, float(rng.uniform(0, np.pi)), ("-z",) if z0 == 0 else ())
            top = z0 + 2 * h[2]
        elif kind == "sphere":
            r = rng.uniform(0.08, 0.25)
            s = Sphere((xy[0], xy[1], z0 + r * 0.9), r)
            top = z0 + 1.8 * r
        else:
            r, hgt = rng.uniform(0.05, 0.22), rng.uniform(0.1, 0.6)
            s = Cylinder((xy[0], xy[1], z0), r, hgt)
            top = z0 + hgt
        tops.append(float(top))
        solids.append(s)
        surf = _solid_surfaces(rng, f"{kind}{k}", s)
        surf.region = "object"
        surfaces.append(surf)
    lo = np.min([s.aabb()[0] for s in solids], axis=0)
    hi = np.max([s.aabb()[1] for s in solids], axis=0)
    centre = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo) / 2)
    R_env = max(4.0, 6.0 * radius)
    R_near = min(4.5 * radius, 0.8 * R_env)  # dense ground where the cameras orbit, coarse beyond
    fam, tex = random_texture(rng, str(rng.choice(FLOOR)))
    gc = np.array([centre[0], centre[1], 0.0])
    desat = float(rng.uniform(0.2, 0.6))
    surfaces.append(Surface("ground_near", lambda r, d: sample_disk(r, gc, R_near, d),
                            np.pi * R_near ** 2, tex, fam, _gloss(rng), region="ground_near", desat=desat))

    def far_ground(r, d):
        smp = sample_disk(r, gc, R_env, d)
        return smp.mask(np.linalg.norm(smp.points_N3[:, :2] - gc[:2], axis=1) >= R_near)
    surfaces.append(Surface("ground_far", far_ground, np.pi * (R_env ** 2 - R_near ** 2), tex, fam, 0.0,
                            region="ground_far", desat=desat))
    fam, tex = random_texture(rng, str(rng.choice(["fbm", "gradient", "stripes", "cells", "blobs", "bricks"])))
    tex = with_decals(rng, tex, (0, 2 * np.pi * R_env, 0.2, 0.6 * R_env), int(rng.integers(3, 8)))
    surfaces.append(Surface("dome", lambda r, d: sample_sphere(r, (centre[0], centre[1], 0.0), R_env, d,
                                                               inward=True, zmin=0.0),
                            2 * np.pi * R_env ** 2, tex, fam, 0.0, region="dome", desat=float(rng.uniform(0.2, 0.6))))
    sun = rng.normal(size=3)
    sun[2] = abs(sun[2]) + 0.5
    sun /= np.linalg.norm(sun)
    ambient = rng.uniform(0.45, 0.65)

    def shade(p, n):
        out = ambient + (1 - ambient) * np.maximum(n @ sun, 0)
        on_ground = (p[:, 2] < 1e-3) & (np.hypot(*(p[:, :2] - centre[:2]).T) < R_env * 0.999)
        dd = np.hypot(*(p[:, :2] - centre[:2]).T)
        out = np.where(on_ground, out * (1 - 0.5 * np.exp(-np.maximum(dd - 0.6 * radius, 0) / (0.4 * radius))), out)
        return np.where(np.linalg.norm(p - gc, axis=1) > 0.97 * R_env, 1.0, out)  # the dome: unlit

    n_float = int(round(floater_fraction * budget))
    rest = budget - n_float
    budgets = {"object": int(0.5 * rest), "ground_near": int(0.25 * rest), "ground_far": int(0.1 * rest)}
    budgets["dome"] = rest - sum(budgets.values())
    parts, spacing = _splat_surfaces(rng, surfaces, budgets, solids, shade)

    def sample_free(r, n):
        out = np.zeros((0, 3))
        while len(out) < n:
            c = centre + r.normal(0, 1.5 * radius, (2 * n + 16, 3))
            c[:, 2] = np.abs(c[:, 2] - centre[2]) + 0.05
            ok = np.ones(len(c), bool)
            for s in solids:
                ok &= ~s.inside(c, margin=-0.05)
            out = np.concatenate([out, c[ok]])
        return out[:n]

    n_near = int(0.7 * n_float)
    where = np.concatenate([near_surface_points(rng, parts, n_near, 0.01, 0.15 * radius),
                            sample_free(rng, n_float - n_near)])
    pal = np.concatenate([palette(rng, 3), [[0.6] * 3]])
    parts.append(floater_splats(rng, where, spacing["object"], pal))
    g = assemble(rng, parts, sh_degree, opaque_fraction)

    def free(c):
        c = np.atleast_2d(c)
        dist = np.linalg.norm(c - centre, axis=1)
        return (dist > 1.3 * radius) & (c[:, 2] > 0.1) & (np.linalg.norm(c[:, :2] - centre[:2], axis=1) < 0.7 * R_env)

    def raycast(o, dvec):
        return _ray_solids(solids, o, dvec)

    targets = centre + rng.normal(0, 0.15 * radius, (256, 3))
    info = {"object_radius": radius, "object_centre": centre.tolist(), "environment_radius": R_env,
            "spacing": spacing, "sun": sun.tolist(), "num_floaters": n_float,
            "surfaces": [{"name": s.name, "texture": s.family, "area": round(s.area, 4), "gloss": s.gloss,
                          "region": s.region, "spacing": round(s.spacing, 5)} for s in surfaces]}
    return SynthScene("object", g, free, raycast, targets, centre, info)
