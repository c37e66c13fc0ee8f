"""Furniture for the synthetic room: solids placed on the floor without overlaps, leaving floor for cameras.

Wall items (cabinets, sofas with a backrest, shelves) stand 2 cm from a wall with their hidden faces
(floor, back) skipped; free-standing items (tables with legs and something on top, chairs, stools,
crates, lamps) stand anywhere with a random yaw. An item is rejected when it would block more than half
of the floor a camera may walk on.
"""
from __future__ import annotations

import numpy as np

from .shapes import Box, Cylinder, Sphere

CAMERA_CLEARANCE = 0.35  # m between a camera centre and a furniture footprint


def room_furniture(rng, W: float, D: float):
    """Solids of 2-5 wall items (cabinets, sofas, shelves) and 1-3 free-standing items (tables, stools)."""
    items, footprints = [], []  # items: (name, [solids]); footprints: (lo_xy, hi_xy)

    gx, gy = np.meshgrid(np.arange(0.55, W - 0.5, 0.1), np.arange(0.55, D - 0.5, 0.1))
    grid = np.stack([gx.ravel(), gy.ravel()], 1)
    blocked = np.zeros(len(grid), bool)

    def fits(lo, hi):
        nonlocal blocked
        if lo[0] < 0.02 or lo[1] < 0.02 or hi[0] > W - 0.02 or hi[1] > D - 0.02:
            return False
        if not all(hi[0] + 0.1 < a[0] or lo[0] > b[0] + 0.1 or hi[1] + 0.1 < a[1] or lo[1] > b[1] + 0.1
                   for a, b in footprints):
            return False
        more = blocked | np.all((grid > lo - CAMERA_CLEARANCE) & (grid < hi + CAMERA_CLEARANCE), axis=1)
        if more.mean() > 0.5:  # keep at least half of the walkable floor free for the camera paths
            return False
        blocked = more
        return True

    for k in range(int(rng.integers(2, 6))):
        for _ in range(30):
            wall = int(rng.integers(4))
            kind = str(rng.choice(["cabinet", "sofa", "shelf"]))
            w = rng.uniform(0.6, 2.0)
            dep, hgt = {"cabinet": (rng.uniform(0.35, 0.6), rng.uniform(0.5, 1.2)),
                        "sofa": (rng.uniform(0.7, 0.95), rng.uniform(0.4, 0.55)),
                        "shelf": (rng.uniform(0.25, 0.4), rng.uniform(1.4, 2.1))}[kind]
            along = W if wall in (0, 1) else D
            if along < w + 0.2:
                continue
            a = rng.uniform(w / 2 + 0.05, along - w / 2 - 0.05)
            gap = 0.02
            # wall 0: y=0, 1: y=D, 2: x=0, 3: x=W
            cx, cy = {0: (a, gap + dep / 2), 1: (a, D - gap - dep / 2), 2: (gap + dep / 2, a), 3: (W - gap - dep / 2, a)}[wall]
            hx, hy = (w / 2, dep / 2) if wall in (0, 1) else (dep / 2, w / 2)
            back = {0: "-y", 1: "+y", 2: "-x", 3: "+x"}[wall]
            lo, hi = np.array([cx - hx, cy - hy]), np.array([cx + hx, cy + hy])
            if not fits(lo, hi):
                continue
            solids = [Box((cx, cy, hgt / 2), (hx, hy, hgt / 2), 0.0, ("-z", back))]
            if kind == "sofa":  # backrest along the wall
                bd = 0.18
                bx, by = {0: (cx, gap + bd / 2), 1: (cx, D - gap - bd / 2), 2: (gap + bd / 2, cy), 3: (W - gap - bd / 2, cy)}[wall]
                bhx, bhy = (hx, bd / 2) if wall in (0, 1) else (bd / 2, hy)
                solids.append(Box((bx, by, hgt + 0.2), (bhx, bhy, 0.2), 0.0, ("-z", back)))
            if kind == "shelf":  # open shelf: back, sides, top and boards, the inside visible
                along_dir = np.array([1.0, 0.0]) if wall in (0, 1) else np.array([0.0, 1.0])
                into = {0: (0, 1), 1: (0, -1), 2: (1, 0), 3: (-1, 0)}[wall]
                base = np.array([cx, cy]) - 0.5 * dep * np.array(into)  # middle of the back edge

                def part(s_mid, s_half, q_mid, q_half, z_mid, z_half, skip=()):
                    c2 = base + s_mid * along_dir + q_mid * np.array(into)
                    h2 = np.abs(s_half * along_dir) + np.abs(q_half * np.array(into, float))
                    return Box((c2[0], c2[1], z_mid), (h2[0], h2[1], z_half), 0.0, skip)

                t = 0.018
                hw2 = w / 2
                solids = [part(0, hw2, t / 2, t / 2, hgt / 2, hgt / 2, ("-z", back)),
                          part(-hw2 + t / 2, t / 2, dep / 2, dep / 2, hgt / 2, hgt / 2, ("-z",)),
                          part(hw2 - t / 2, t / 2, dep / 2, dep / 2, hgt / 2, hgt / 2, ("-z",)),
                          part(0, hw2, dep / 2, dep / 2, hgt - t / 2, t / 2)]
                for z in np.linspace(0.05, hgt - 0.1, int(rng.integers(3, 6)))[:-1]:
                    solids.append(part(0, hw2 - t, dep / 2, dep / 2 - 0.01, z + t / 2, t / 2))
            footprints.append((lo, hi))
            items.append((f"{kind}{k}", solids))
            break
    for k in range(int(rng.integers(1, 4))):
        for _ in range(30):
            kind = str(rng.choice(["table", "table", "chair", "stool", "crate", "lamp"]))
            yaw = float(rng.uniform(0, np.pi))
            if kind == "table":
                hw, hd, ht = rng.uniform(0.4, 0.9), rng.uniform(0.3, 0.5), rng.uniform(0.68, 0.78)
            elif kind in ("stool", "lamp"):
                hw = hd = rng.uniform(0.15, 0.3)
                ht = rng.uniform(0.4, 0.9)
            elif kind == "chair":
                hw = hd = rng.uniform(0.2, 0.25)
                ht = 0.9
            else:
                hw, hd, ht = rng.uniform(0.2, 0.45), rng.uniform(0.2, 0.45), rng.uniform(0.3, 0.8)
            c = np.array([rng.uniform(0.8, W - 0.8), rng.uniform(0.8, D - 0.8)])
            r = np.hypot(hw, hd)
            lo, hi = c - r, c + r
            if not fits(lo, hi):
                continue
            if kind == "table":
                th = rng.uniform(0.03, 0.06)
                solids = [Box((c[0], c[1], ht - th / 2), (hw, hd, th / 2), yaw)]
                leg = rng.uniform(0.025, 0.045)
                Rz = solids[0].R[:2, :2]
                for sx in (-1, 1):
                    for sy in (-1, 1):
                        p = c + Rz @ np.array([sx * (hw - 2 * leg), sy * (hd - 2 * leg)])
                        solids.append(Box((p[0], p[1], (ht - th) / 2), (leg, leg, (ht - th) / 2), yaw, ("-z", "+z")))
                if rng.random() < 0.7:  # something on the table
                    rr = rng.uniform(0.06, 0.15)
                    p = c + Rz @ np.array([rng.uniform(-0.5, 0.5) * hw, rng.uniform(-0.5, 0.5) * hd])
                    solids.append(Sphere((p[0], p[1], ht + rr), rr) if rng.random() < 0.5
                                  else Cylinder((p[0], p[1], ht), rr, rng.uniform(0.1, 0.35)))
            elif kind == "chair":  # seat, four legs, backrest
                seat, st = rng.uniform(0.42, 0.5), 0.04
                solids = [Box((c[0], c[1], seat - st / 2), (hw, hd, st / 2), yaw)]
                Rz = solids[0].R[:2, :2]
                leg = 0.02
                for sx in (-1, 1):
                    for sy in (-1, 1):
                        p = c + Rz @ np.array([sx * (hw - leg), sy * (hd - leg)])
                        solids.append(Box((p[0], p[1], (seat - st) / 2), (leg, leg, (seat - st) / 2), yaw, ("-z", "+z")))
                p = c + Rz @ np.array([-(hw - 0.02), 0.0])
                back = rng.uniform(0.35, 0.5)
                solids.append(Box((p[0], p[1], seat + back / 2), (0.02, hd, back / 2), yaw, ("-z",)))
            elif kind == "lamp":  # a pole on a foot with a shade
                solids = [Cylinder((c[0], c[1], 0.0), hw, 0.03),
                          Cylinder((c[0], c[1], 0.03), 0.015, 1.3, caps=(False, False)),
                          Cylinder((c[0], c[1], 1.3), rng.uniform(0.12, 0.22), rng.uniform(0.15, 0.3), caps=(True, True))]
            elif kind == "stool":
                solids = [Cylinder((c[0], c[1], 0.0), hw, ht)]
            else:
                solids = [Box((c[0], c[1], ht / 2), (hw, hd, ht / 2), yaw, ("-z",))]
            footprints.append((lo, hi))
            items.append((f"{kind}{k}", solids))
            break
    return items, footprints
