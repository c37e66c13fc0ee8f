"""Procedural surface textures for synthetic scenes: ``Texture(uv_N2) -> rgb_N3`` in [0, 1].

A texture is drawn from one of :data:`FAMILIES` with its own parameters and palette (all from the given
``numpy.random.Generator``), so every surface of every seed looks different. ``uv`` are surface
coordinates in scene units (metres), so pattern sizes are physical (a brick is ~25 cm wide on any wall).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

Texture = Callable[[np.ndarray], np.ndarray]


# ----------------------------------------------------------------------------------------- colour helpers
def hsv_to_rgb(h, s, v) -> np.ndarray:
    """Vectorized HSV (h in [0,1)) -> RGB (..., 3)."""
    h, s, v = np.broadcast_arrays(np.asarray(h, np.float64) % 1.0, np.asarray(s, np.float64), np.asarray(v, np.float64))
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = np.stack([np.stack(c, -1) for c in ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))])
    return np.take_along_axis(table, i[None, ..., None].repeat(3, -1), 0)[0]


def palette(rng: np.random.Generator, n: int, muted: bool = True) -> np.ndarray:
    """``n`` related colours (n, 3): a base hue with neighbours or a complement, varied value."""
    base = rng.random()
    scheme = rng.integers(3)
    hues = base + {0: rng.normal(0, 0.04, n), 1: np.arange(n) * rng.uniform(0.05, 0.15),
                   2: (np.arange(n) % 2) * 0.5 + rng.normal(0, 0.03, n)}[int(scheme)]
    smax = 0.55 if muted else 0.9
    sat = rng.uniform(0.05, smax, n) if rng.random() < 0.8 else rng.uniform(0.5, 0.95, n)
    val = rng.uniform(0.2, 0.95, n)
    order = np.argsort(val)  # keep contrast: spread values apart
    val[order] = np.sort(val)[::-1] if rng.random() < 0.5 else np.sort(val)
    return hsv_to_rgb(hues, sat, val)


def _mix(c0, c1, t) -> np.ndarray:
    t = np.clip(t, 0, 1)[:, None]
    return c0[None] * (1 - t) + c1[None] * t


def _ramp(colors: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Piecewise-linear colour ramp through ``colors`` for t in [0, 1]."""
    k = len(colors) - 1
    x = np.clip(t, 0, 1) * k
    i = np.minimum(np.floor(x).astype(int), k - 1)
    f = (x - i)[:, None]
    return colors[i] * (1 - f) + colors[i + 1] * f


def _rotate(uv: np.ndarray, angle: float, offset) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return (uv - np.asarray(offset)) @ np.array([[c, -s], [s, c]])


# ------------------------------------------------------------------------------------------------- noise
class ValueNoise:
    """Seeded 2D value noise on a hashed integer lattice, smoothstep interpolated; values in [0, 1]."""

    def __init__(self, rng: np.random.Generator):
        self.perm = rng.permutation(256).astype(np.int64)
        self.vals = rng.random(256)

    def _hash(self, ix, iy):
        return self.vals[self.perm[(self.perm[ix & 255] + iy) & 255]]

    def __call__(self, uv: np.ndarray) -> np.ndarray:
        x, y = uv[:, 0], uv[:, 1]
        ix, iy = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        fx, fy = x - ix, y - iy
        sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
        a, b = self._hash(ix, iy), self._hash(ix + 1, iy)
        c, d = self._hash(ix, iy + 1), self._hash(ix + 1, iy + 1)
        return (a * (1 - sx) + b * sx) * (1 - sy) + (c * (1 - sx) + d * sx) * sy

    def fbm(self, uv: np.ndarray, octaves: int = 4, gain: float = 0.5) -> np.ndarray:
        total, amp, norm = np.zeros(len(uv)), 1.0, 0.0
        for o in range(octaves):
            total += amp * self(uv * (2.0 ** o) + 17.3 * o)
            norm += amp
            amp *= gain
        return total / norm


# ---------------------------------------------------------------------------------------------- families
def _checker(rng):
    c = palette(rng, 2)
    size, ang, off = rng.uniform(0.08, 0.6), rng.uniform(0, np.pi), rng.uniform(-1, 1, 2)
    return lambda uv: np.where(((np.floor(_rotate(uv, ang, off) / size).sum(1)) % 2 == 0)[:, None], c[0], c[1])


def _stripes(rng):
    c = palette(rng, int(rng.integers(2, 5)))
    period, ang, off = rng.uniform(0.05, 0.5), rng.uniform(0, np.pi), rng.uniform(-1, 1, 2)
    hard = rng.random() < 0.6

    def tex(uv):
        x = _rotate(uv, ang, off)[:, 0] / period
        if hard:
            return c[np.floor(x).astype(int) % len(c)]
        return _ramp(c, 0.5 + 0.5 * np.sin(2 * np.pi * x))
    return tex


def _fbm(rng):
    c, noise = palette(rng, int(rng.integers(2, 4))), ValueNoise(rng)
    freq, octaves = rng.uniform(1.5, 12.0), int(rng.integers(3, 6))
    return lambda uv: _ramp(c, noise.fbm(uv * freq, octaves) * 1.6 - 0.3)


def _cells(rng):
    """Voronoi-like cells: a colour per cell from a jittered lattice, darker borders."""
    size = rng.uniform(0.06, 0.4)
    c = palette(rng, 5)
    border = c[int(np.argmin(c.sum(1)))] * rng.uniform(0.3, 0.8)
    lut_rng = np.random.default_rng(rng.integers(1 << 62))
    jit_x, jit_y, pick = lut_rng.random(4096), lut_rng.random(4096), lut_rng.integers(0, 5, 4096)
    width = rng.uniform(0.02, 0.12)

    def tex(uv):
        g = uv / size
        base = np.floor(g).astype(np.int64)
        best = np.full((len(uv), 2), np.inf)
        best_id = np.zeros(len(uv), np.int64)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                cx, cy = base[:, 0] + dx, base[:, 1] + dy
                h = (cx * 73856093 ^ cy * 19349663) % 4096
                d = np.hypot(cx + jit_x[h] - g[:, 0], cy + jit_y[h] - g[:, 1])
                closer = d < best[:, 0]
                best[:, 1] = np.where(closer, best[:, 0], np.minimum(best[:, 1], d))
                best[:, 0] = np.where(closer, d, best[:, 0])
                best_id = np.where(closer, h, best_id)
        edge = (best[:, 1] - best[:, 0]) < width
        return np.where(edge[:, None], border[None], c[pick[best_id]])
    return tex


def _gradient(rng):
    c, noise = palette(rng, int(rng.integers(2, 4))), ValueNoise(rng)
    ang, scale, amp = rng.uniform(0, 2 * np.pi), rng.uniform(0.5, 4.0), rng.uniform(0.0, 0.25)
    d = np.array([np.cos(ang), np.sin(ang)])
    return lambda uv: _ramp(c, np.abs(((uv @ d) / scale) % 2.0 - 1.0) + amp * (noise.fbm(uv * 3.0, 3) - 0.5))


def _bricks(rng):
    c = palette(rng, 3)
    mortar = hsv_to_rgb(rng.random(), rng.uniform(0, 0.15), rng.uniform(0.55, 0.9))
    w, h = rng.uniform(0.1, 0.45), rng.uniform(0.05, 0.2)
    if rng.random() < 0.3:  # square tiles
        h = w = rng.uniform(0.1, 0.4)
    gap, shift, ang = rng.uniform(0.006, 0.02), rng.choice([0.5, 0.5, 0.25, 0.0]), rng.choice([0.0, np.pi / 2])
    var_rng = np.random.default_rng(rng.integers(1 << 62))
    jitter = var_rng.normal(0, 0.08, (4096, 3))
    pick = var_rng.integers(0, 3, 4096)

    def tex(uv):
        p = _rotate(uv, ang, (0, 0))
        row = np.floor(p[:, 1] / h).astype(np.int64)
        x = p[:, 0] / w + shift * row
        col = np.floor(x).astype(np.int64)
        fx, fy = (x - col) * w, (p[:, 1] / h - row) * h
        in_mortar = (fx < gap) | (fy < gap)
        hsh = (col * 2654435761 ^ row * 40503) % 4096
        brick = np.clip(c[pick[hsh]] + jitter[hsh], 0, 1)
        return np.where(in_mortar[:, None], mortar[None], brick)
    return tex


def _wood(rng):
    c = palette(rng, 2)
    c = np.sort(c, axis=0) if rng.random() < 0.5 else c
    noise = ValueNoise(rng)
    ring, ang, centre = rng.uniform(0.01, 0.05), rng.uniform(0, np.pi), rng.uniform(-2, 2, 2)
    stretch, turb = rng.uniform(4, 20), rng.uniform(0.2, 1.5)

    def tex(uv):
        p = _rotate(uv, ang, centre)
        r = np.hypot(p[:, 0] / stretch, p[:, 1]) + turb * ring * noise.fbm(p * [2.0, 10.0], 3)
        t = 0.5 + 0.5 * np.sin(2 * np.pi * r / ring)
        return _mix(c[0], c[1], t ** 3)
    return tex


def _blobs(rng):
    c = palette(rng, int(rng.integers(3, 6)), muted=False)
    bg = palette(rng, 1)[0]
    size, density = rng.uniform(0.04, 0.3), rng.uniform(0.3, 0.9)
    var_rng = np.random.default_rng(rng.integers(1 << 62))
    jx, jy, pick = var_rng.random(4096), var_rng.random(4096), var_rng.integers(0, len(c), 4096)
    present, radius = var_rng.random(4096) < density, var_rng.uniform(0.15, 0.45, 4096)

    def tex(uv):
        g = uv / size
        base = np.floor(g).astype(np.int64)
        out = np.repeat(bg[None], len(uv), 0)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                cx, cy = base[:, 0] + dx, base[:, 1] + dy
                h = (cx * 92837111 ^ cy * 689287499) % 4096
                d = np.hypot(cx + jx[h] - g[:, 0], cy + jy[h] - g[:, 1])
                inside = present[h] & (d < radius[h] * 1.6)
                out = np.where(inside[:, None], c[pick[h]], out)
        return out
    return tex


def _marble(rng):
    c, noise = palette(rng, 3), ValueNoise(rng)
    freq, turb, ang = rng.uniform(2, 10), rng.uniform(2, 8), rng.uniform(0, np.pi)

    def tex(uv):
        p = _rotate(uv, ang, (0, 0))
        t = 0.5 + 0.5 * np.sin(freq * p[:, 0] + turb * noise.fbm(p * 2.5, 5))
        return _ramp(c, t ** 0.7)
    return tex


def _plaid(rng):
    c = palette(rng, 3)
    p1, p2, w = rng.uniform(0.05, 0.3), rng.uniform(0.05, 0.3), rng.uniform(0.2, 0.5)
    ang = rng.uniform(0, np.pi)

    def tex(uv):
        p = _rotate(uv, ang, (0, 0))
        a = ((p[:, 0] / p1) % 1.0) < w
        b = ((p[:, 1] / p2) % 1.0) < w
        return np.where((a & b)[:, None], c[2], np.where((a | b)[:, None], c[1], c[0]))
    return tex


def _dots(rng):
    c = palette(rng, 2)
    period, rad, ang = rng.uniform(0.04, 0.25), rng.uniform(0.15, 0.4), rng.uniform(0, np.pi)
    stagger = rng.random() < 0.5

    def tex(uv):
        g = _rotate(uv, ang, (0, 0)) / period
        if stagger:
            g = g + np.stack([0.5 * (np.floor(g[:, 1]) % 2), np.zeros(len(g))], 1)
        f = g - np.floor(g) - 0.5
        return np.where((np.hypot(f[:, 0], f[:, 1]) < rad)[:, None], c[1], c[0])
    return tex


def _rings(rng):
    """Concentric rings / circles (targets, rugs, plates)."""
    c = palette(rng, int(rng.integers(2, 5)), muted=False)
    period, centre = rng.uniform(0.03, 0.2), rng.uniform(-1.5, 1.5, 2)
    return lambda uv: c[np.floor(np.hypot(*(uv - centre).T) / period).astype(int) % len(c)]


def _plain(rng):
    """Painted surface: one colour with faint low-frequency mottling (most real walls)."""
    c, noise = palette(rng, 1)[0], ValueNoise(rng)
    amp, freq = rng.uniform(0.03, 0.12), rng.uniform(1.0, 6.0)
    return lambda uv: np.clip(c[None] * (1 + amp * (noise.fbm(uv * freq, 4)[:, None] * 2 - 1)), 0, 1)


FAMILIES: dict[str, Callable[[np.random.Generator], Texture]] = {
    "checker": _checker, "stripes": _stripes, "fbm": _fbm, "cells": _cells, "gradient": _gradient,
    "bricks": _bricks, "wood": _wood, "blobs": _blobs, "marble": _marble, "plaid": _plaid, "dots": _dots,
    "rings": _rings, "plain": _plain,
}


def random_texture(rng: np.random.Generator, family: str | None = None) -> tuple[str, Texture]:
    """A texture of ``family`` (or a random one) with random parameters; returns (family, texture)."""
    if family is None:
        family = str(rng.choice(list(FAMILIES)))
    return family, FAMILIES[family](rng)


def with_decals(rng: np.random.Generator, base: Texture, extent_uv: tuple[float, float, float, float],
                count: int) -> Texture:
    """``base`` with ``count`` framed rectangles (posters, paintings, windows) of other textures on it.

    extent_uv: (u0, u1, v0, v1) of the surface, decals are placed inside it.
    """
    u0, u1, v0, v1 = extent_uv
    decals = []
    for _ in range(count):
        w = rng.uniform(0.25, min(1.5, 0.6 * (u1 - u0)))
        h = rng.uniform(0.25, min(1.2, 0.6 * (v1 - v0)))
        cu, cv = rng.uniform(u0 + w / 2, u1 - w / 2), rng.uniform(v0 + h / 2, v1 - h / 2)
        frame = rng.uniform(0.0, 0.05)
        frame_col = palette(rng, 1)[0] * rng.uniform(0.2, 1.0)
        decals.append((cu, cv, w / 2, h / 2, frame, frame_col, random_texture(rng)[1]))

    def tex(uv):
        out = base(uv)
        for cu, cv, hw, hh, frame, frame_col, t in decals:
            du, dv = np.abs(uv[:, 0] - cu), np.abs(uv[:, 1] - cv)
            inside = (du < hw) & (dv < hh)
            if not inside.any():
                continue
            inner = inside & (du < hw - frame) & (dv < hh - frame)
            out[inside] = frame_col
            out[inner] = t(uv[inner])
        return out
    return tex
