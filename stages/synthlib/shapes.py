"""Solid primitives (oriented box, z-cylinder, sphere) and surface samplers for synthetic scenes.

A sampler returns :class:`Samples`: points on a surface at a target spacing ``d`` (stratified: jittered
grid, sunflower disk or Fibonacci sphere, so there are no gaps larger than about one spacing), their unit
normals (pointing to the visible side), one unit tangent, and 2D surface coordinates ``uv`` in scene
units for the texture. Solids also answer ``inside(points)`` (to drop surface samples buried in another
solid of a union) and ``ray_hit`` (to keep cameras away from surfaces).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GOLDEN = np.pi * (3.0 - np.sqrt(5.0))


@dataclass
class Samples:
    points_N3: np.ndarray
    normals_N3: np.ndarray
    tangents_N3: np.ndarray
    uv_N2: np.ndarray

    def __len__(self) -> int:
        return len(self.points_N3)

    def mask(self, keep: np.ndarray) -> "Samples":
        return Samples(self.points_N3[keep], self.normals_N3[keep], self.tangents_N3[keep], self.uv_N2[keep])

    @staticmethod
    def cat(parts: list["Samples"]) -> "Samples":
        if not parts:
            z3, z2 = np.zeros((0, 3)), np.zeros((0, 2))
            return Samples(z3, z3, z3, z2)
        return Samples(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                         ("points_N3", "normals_N3", "tangents_N3", "uv_N2")))


def sample_rect(rng, origin, axis_a, axis_b, len_a: float, len_b: float, d: float, flip: bool = False) -> Samples:
    """A rectangle origin + u a + v b (u in [0, len_a], v in [0, len_b]) on a jittered grid of spacing ~d.

    The normal is a x b (or its opposite with ``flip``)."""
    a, b = np.asarray(axis_a, float), np.asarray(axis_b, float)
    na, nb = max(1, int(round(len_a / d))), max(1, int(round(len_b / d)))
    iu, iv = np.meshgrid(np.arange(na), np.arange(nb), indexing="ij")
    u = (iu.ravel() + 0.5 + rng.uniform(-0.35, 0.35, na * nb)) * (len_a / na)
    v = (iv.ravel() + 0.5 + rng.uniform(-0.35, 0.35, na * nb)) * (len_b / nb)
    pts = np.asarray(origin, float)[None] + u[:, None] * a + v[:, None] * b
    n = np.cross(a, b) * (-1.0 if flip else 1.0)
    m = len(u)
    return Samples(pts, np.repeat(n[None], m, 0), np.repeat(a[None], m, 0), np.stack([u, v], 1))


def sample_disk(rng, centre, radius: float, d: float, normal_up: bool = True) -> Samples:
    """A horizontal disk (sunflower pattern with jitter), normal +z (or -z)."""
    n = max(1, int(round(np.pi * radius ** 2 / d ** 2)))
    k = np.arange(n) + 0.5
    r = radius * np.sqrt(k / n) + rng.uniform(-0.3, 0.3, n) * d
    r = np.clip(r, 0, radius)
    th = k * GOLDEN + rng.uniform(-0.3, 0.3, n) * d / np.maximum(r, d)
    xy = np.stack([r * np.cos(th), r * np.sin(th)], 1)
    pts = np.concatenate([xy, np.zeros((n, 1))], 1) + np.asarray(centre, float)[None]
    nz = np.array([0.0, 0.0, 1.0 if normal_up else -1.0])
    return Samples(pts, np.repeat(nz[None], n, 0), np.repeat(np.array([[1.0, 0, 0]]), n, 0), xy.copy())


def sample_sphere(rng, centre, radius: float, d: float, inward: bool = False, zmin: float = -1.0) -> Samples:
    """A sphere (Fibonacci lattice with jitter); ``zmin`` in [-1, 1] keeps the cap z/r >= zmin (domes)."""
    area_frac = (1.0 - zmin) / 2.0
    n = max(4, int(round(4 * np.pi * radius ** 2 * area_frac / d ** 2)))
    k = np.arange(n) + 0.5 + rng.uniform(-0.3, 0.3, n)
    z = 1.0 - (1.0 - zmin) * k / n
    z = np.clip(z, zmin, 1.0)
    th = np.arange(n) * GOLDEN + rng.uniform(-0.3, 0.3, n) * d / radius
    s = np.sqrt(np.maximum(0.0, 1 - z * z))
    dirs = np.stack([s * np.cos(th), s * np.sin(th), z], 1)
    tang = np.stack([-np.sin(th), np.cos(th), np.zeros(n)], 1)
    uv = np.stack([radius * np.mod(th, 2 * np.pi), radius * np.arcsin(z)], 1)
    return Samples(np.asarray(centre, float)[None] + radius * dirs, -dirs if inward else dirs, tang, uv)


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Box:
    """An oriented box: centre, half extents (hx, hy, hz), rotation ``yaw`` about z."""

    centre: np.ndarray
    half: np.ndarray
    yaw: float = 0.0
    skip_faces: tuple[str, ...] = ()  # of "-x +x -y +y -z +z" (hidden faces: on the floor, against a wall)

    def __post_init__(self):
        self.centre, self.half = np.asarray(self.centre, float), np.asarray(self.half, float)
        self.R = _yaw_matrix(self.yaw)

    def to_local(self, p):
        return (np.asarray(p, float) - self.centre) @ self.R

    def inside(self, p, margin: float = 0.0) -> np.ndarray:
        return np.all(np.abs(self.to_local(p)) < self.half - margin, axis=1)

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        ext = np.abs(self.R) @ self.half
        return self.centre - ext, self.centre + ext

    def sample(self, rng, d: float) -> Samples:
        parts, h = [], self.half
        for axis in range(3):
            for sign in (-1, 1):
                name = ("-" if sign < 0 else "+") + "xyz"[axis]
                if name in self.skip_faces:
                    continue
                a_ax, b_ax = [(1, 2), (2, 0), (0, 1)][axis]
                e = np.eye(3)
                a, b = e[a_ax], e[b_ax]
                origin = sign * h[axis] * e[axis] - h[a_ax] * a - h[b_ax] * b
                s = sample_rect(rng, origin, a, b, 2 * h[a_ax], 2 * h[b_ax], d, flip=sign < 0)
                s.uv_N2 = s.uv_N2 + 7.1 * axis + 3.3 * (sign > 0)  # decorrelate faces of one texture
                parts.append(s)
        s = Samples.cat(parts)
        return Samples(s.points_N3 @ self.R.T + self.centre, s.normals_N3 @ self.R.T, s.tangents_N3 @ self.R.T, s.uv_N2)


@dataclass
class Cylinder:
    """A vertical cylinder: base centre, radius, height."""

    base: np.ndarray
    radius: float
    height: float
    caps: tuple[bool, bool] = (False, True)  # (bottom, top)

    def __post_init__(self):
        self.base = np.asarray(self.base, float)

    def inside(self, p, margin: float = 0.0) -> np.ndarray:
        q = np.asarray(p, float) - self.base
        return (np.hypot(q[:, 0], q[:, 1]) < self.radius - margin) & (q[:, 2] > margin) & (q[:, 2] < self.height - margin)

    def aabb(self):
        r = np.array([self.radius, self.radius, 0.0])
        return self.base - r, self.base + r + np.array([0, 0, self.height])

    def sample(self, rng, d: float) -> Samples:
        circ = 2 * np.pi * self.radius
        s = sample_rect(rng, (0, 0, 0), (1, 0, 0), (0, 0, 1), circ, self.height, d)
        th = s.uv_N2[:, 0] / self.radius
        radial = np.stack([np.cos(th), np.sin(th), np.zeros(len(th))], 1)
        side = Samples(self.base + self.radius * radial + np.outer(s.uv_N2[:, 1], [0, 0, 1.0]), radial,
                       np.repeat(np.array([[0, 0, 1.0]]), len(th), 0), s.uv_N2)
        parts = [side]
        for top, want in ((False, self.caps[0]), (True, self.caps[1])):
            if want:
                c = self.base + np.array([0, 0, self.height if top else 0.0])
                cap = sample_disk(rng, c, self.radius, d, normal_up=top)
                cap.uv_N2 = cap.uv_N2 + 11.0
                parts.append(cap)
        return Samples.cat(parts)


@dataclass
class Sphere:
    centre: np.ndarray
    radius: float

    def __post_init__(self):
        self.centre = np.asarray(self.centre, float)

    def inside(self, p, margin: float = 0.0) -> np.ndarray:
        return np.linalg.norm(np.asarray(p, float) - self.centre, axis=1) < self.radius - margin

    def aabb(self):
        return self.centre - self.radius, self.centre + self.radius

    def sample(self, rng, d: float) -> Samples:
        return sample_sphere(rng, self.centre, self.radius, d)


def ray_aabb(origins_R3, dirs_R3, lo, hi) -> np.ndarray:
    """Entry distance of rays into an axis-aligned box (inf where they miss; 0 when starting inside)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs_R3
        t0, t1 = (lo - origins_R3) * inv, (hi - origins_R3) * inv
    tmin = np.nanmax(np.minimum(t0, t1), axis=1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=1)
    hit = (tmax >= np.maximum(tmin, 0.0))
    return np.where(hit, np.maximum(tmin, 0.0), np.inf)


def ray_exit_aabb(origins_R3, dirs_R3, lo, hi) -> np.ndarray:
    """Exit distance of rays that start inside an axis-aligned box (room walls seen from inside)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs_R3
        t0, t1 = (lo - origins_R3) * inv, (hi - origins_R3) * inv
    return np.nanmin(np.maximum(t0, t1), axis=1)


def rotmat_to_wxyz(R_N33: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) -> unit wxyz quaternions (N, 4), w >= 0 (vectorized Shepperd)."""
    R = np.asarray(R_N33, np.float64)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([tr, m00, m11, m22], 1)
    k = np.argmax(cand, axis=1)
    q = np.empty((len(R), 4))
    for case in range(4):
        sel = k == case
        if not sel.any():
            continue
        r = R[sel]
        if case == 0:
            s = np.sqrt(1.0 + tr[sel]) * 2
            q[sel] = np.stack([0.25 * s, (r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s,
                               (r[:, 1, 0] - r[:, 0, 1]) / s], 1)
        elif case == 1:
            s = np.sqrt(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2]) * 2
            q[sel] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / s, 0.25 * s, (r[:, 0, 1] + r[:, 1, 0]) / s,
                               (r[:, 0, 2] + r[:, 2, 0]) / s], 1)
        elif case == 2:
            s = np.sqrt(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2]) * 2
            q[sel] = np.stack([(r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 0, 1] + r[:, 1, 0]) / s, 0.25 * s,
                               (r[:, 1, 2] + r[:, 2, 1]) / s], 1)
        else:
            s = np.sqrt(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1]) * 2
            q[sel] = np.stack([(r[:, 1, 0] - r[:, 0, 1]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s,
                               (r[:, 1, 2] + r[:, 2, 1]) / s, 0.25 * s], 1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q
