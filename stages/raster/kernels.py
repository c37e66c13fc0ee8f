"""numba kernels of the CPU rasterizer: projection + SH colour, tile binning, per-tile compositing.

The semantics are the INRIA rasterizer's (diff-gaussian-rasterization, ``cuda_rasterizer/forward.cu``)
with the pixel convention of DESIGN.md: pixel (i, j) is sampled at its centre (i + 0.5, j + 0.5) and
u = fx X / Z + cx. Two exact work-savers that do not change any pixel:

- a Gaussian with opacity < 1/255 can never pass the alpha test and is dropped;
- inside a tile, a Gaussian is evaluated only over the bounding box of its ellipse
  ``alpha >= 1/255`` (plus a one-pixel margin); outside it the alpha test would fail anyway. Tiles that
  the box misses are dropped from the Gaussian's INRIA tile rectangle.

Every kernel is compiled with ``cache=True`` so that a new process loads machine code from
``__pycache__`` instead of compiling again.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ..gaussians.model import SH_C0, SH_C1, SH_C2, SH_C3

TILE = 16
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
LOW_PASS = 0.3



@njit(cache=True, inline="always")
def _sh_basis(x: float, y: float, z: float, k: int, out_K: np.ndarray) -> None:
    """The first ``k`` real SH basis values at the unit direction (x, y, z), 3DGS order and signs."""
    out_K[0] = SH_C0
    if k > 1:
        out_K[1] = -SH_C1 * y
        out_K[2] = SH_C1 * z
        out_K[3] = -SH_C1 * x
    if k > 4:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out_K[4] = SH_C2[0] * xy
        out_K[5] = SH_C2[1] * yz
        out_K[6] = SH_C2[2] * (2.0 * zz - xx - yy)
        out_K[7] = SH_C2[3] * xz
        out_K[8] = SH_C2[4] * (xx - yy)
        if k > 9:
            out_K[9] = SH_C3[0] * y * (3.0 * xx - yy)
            out_K[10] = SH_C3[1] * xy * z
            out_K[11] = SH_C3[2] * y * (4.0 * zz - xx - yy)
            out_K[12] = SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy)
            out_K[13] = SH_C3[4] * x * (4.0 * zz - xx - yy)
            out_K[14] = SH_C3[5] * z * (xx - yy)
            out_K[15] = SH_C3[6] * x * (xx - 3.0 * yy)


@njit(parallel=True, cache=True)
def project(means_N3, quats_N4, scales_N3, opac_N, sh_NK3, Rcw_33, tcw_3, fx, fy, cx, cy, width, height, near,
            xy_N2, conic_N3, depth_N, rgb_N3, rect_N4):
    """EWA-project every Gaussian (writes the ``*_N*`` outputs in place).

    xy_N2:    (N, 2) f32 mean in pixels (DESIGN convention)
    conic_N3: (N, 3) f32 inverse 2D covariance (a, b, c) with the 0.3 px low-pass added
    depth_N:  (N,)   f32 camera z of the mean
    rgb_N3:   (N, 3) f32 max(SH + 0.5, 0) along camera centre -> mean
    rect_N4:  (N, 4) i32 touched tiles [tx0, ty0, tx1, ty1); tx1 <= tx0 marks a culled Gaussian
    """
    n = means_N3.shape[0]
    k = sh_NK3.shape[1]
    tiles_x = (width + TILE - 1) // TILE
    tiles_y = (height + TILE - 1) // TILE
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lim_xp, lim_xn = (width - cx) / fx + 0.3 * tan_x, cx / fx + 0.3 * tan_x
    lim_yp, lim_yn = (height - cy) / fy + 0.3 * tan_y, cy / fy + 0.3 * tan_y
    # camera centre -R^T t
    cam0 = -(Rcw_33[0, 0] * tcw_3[0] + Rcw_33[1, 0] * tcw_3[1] + Rcw_33[2, 0] * tcw_3[2])
    cam1 = -(Rcw_33[0, 1] * tcw_3[0] + Rcw_33[1, 1] * tcw_3[1] + Rcw_33[2, 1] * tcw_3[2])
    cam2 = -(Rcw_33[0, 2] * tcw_3[0] + Rcw_33[1, 2] * tcw_3[1] + Rcw_33[2, 2] * tcw_3[2])
    for i in prange(n):
        rect_N4[i, 0] = 0
        rect_N4[i, 2] = 0
        o = float(opac_N[i])
        if not (o >= ALPHA_MIN):
            continue
        mx, my, mz = float(means_N3[i, 0]), float(means_N3[i, 1]), float(means_N3[i, 2])
        px = Rcw_33[0, 0] * mx + Rcw_33[0, 1] * my + Rcw_33[0, 2] * mz + tcw_3[0]
        py = Rcw_33[1, 0] * mx + Rcw_33[1, 1] * my + Rcw_33[1, 2] * mz + tcw_3[1]
        pz = Rcw_33[2, 0] * mx + Rcw_33[2, 1] * my + Rcw_33[2, 2] * mz + tcw_3[2]
        if not (pz > near):
            continue
        # 3D covariance M M^T, M = R(q) diag(s)
        w, qx, qy, qz = float(quats_N4[i, 0]), float(quats_N4[i, 1]), float(quats_N4[i, 2]), float(quats_N4[i, 3])
        sx, sy, sz = float(scales_N3[i, 0]), float(scales_N3[i, 1]), float(scales_N3[i, 2])
        m00, m01, m02 = (1 - 2 * (qy * qy + qz * qz)) * sx, 2 * (qx * qy - w * qz) * sy, 2 * (qx * qz + w * qy) * sz
        m10, m11, m12 = 2 * (qx * qy + w * qz) * sx, (1 - 2 * (qx * qx + qz * qz)) * sy, 2 * (qy * qz - w * qx) * sz
        m20, m21, m22 = 2 * (qx * qz - w * qy) * sx, 2 * (qy * qz + w * qx) * sy, (1 - 2 * (qx * qx + qy * qy)) * sz
        # T = J Rcw, rows t0, t1; J with the clamped tangent (1.3x the field of view)
        tx = pz * min(lim_xp, max(-lim_xn, px / pz))
        ty = pz * min(lim_yp, max(-lim_yn, py / pz))
        j00, j02 = fx / pz, -fx * tx / (pz * pz)
        j11, j12 = fy / pz, -fy * ty / (pz * pz)
        t00 = j00 * Rcw_33[0, 0] + j02 * Rcw_33[2, 0]
        t01 = j00 * Rcw_33[0, 1] + j02 * Rcw_33[2, 1]
        t02 = j00 * Rcw_33[0, 2] + j02 * Rcw_33[2, 2]
        t10 = j11 * Rcw_33[1, 0] + j12 * Rcw_33[2, 0]
        t11 = j11 * Rcw_33[1, 1] + j12 * Rcw_33[2, 1]
        t12 = j11 * Rcw_33[1, 2] + j12 * Rcw_33[2, 2]
        # G = T M (2x3); cov2d = G G^T
        g00 = t00 * m00 + t01 * m10 + t02 * m20
        g01 = t00 * m01 + t01 * m11 + t02 * m21
        g02 = t00 * m02 + t01 * m12 + t02 * m22
        g10 = t10 * m00 + t11 * m10 + t12 * m20
        g11 = t10 * m01 + t11 * m11 + t12 * m21
        g12 = t10 * m02 + t11 * m12 + t12 * m22
        a = g00 * g00 + g01 * g01 + g02 * g02 + LOW_PASS
        b = g00 * g10 + g01 * g11 + g02 * g12
        c = g10 * g10 + g11 * g11 + g12 * g12 + LOW_PASS
        det = a * c - b * b
        if not (det > 0.0):
            continue
        u = fx * px / pz + cx
        v = fy * py / pz + cy
        mid = 0.5 * (a + c)
        radius = float(math.ceil(min(3.0 * math.sqrt(mid + math.sqrt(max(0.1, mid * mid - det))), 1e9)))
        # INRIA's getRect on the pixel-index position (u - 0.5, v - 0.5); clipped as floats (no int overflow)
        tx0 = int(min(max((u - 0.5 - radius) / TILE, 0.0), tiles_x))
        tx1 = int(min(max((u - 0.5 + radius + TILE - 1) / TILE, 0.0), tiles_x))
        ty0 = int(min(max((v - 0.5 - radius) / TILE, 0.0), tiles_y))
        ty1 = int(min(max((v - 0.5 + radius + TILE - 1) / TILE, 0.0), tiles_y))
        # pixel indices that the alpha >= 1/255 ellipse can reach (bounding box, one-pixel margin)
        r2 = 2.0 * math.log(o / ALPHA_MIN)
        ex, ey = math.sqrt(r2 * a), math.sqrt(r2 * c)
        bx0, bx1 = math.floor(max(u - ex - 1.5, -1.0)), math.floor(min(u + ex + 0.5, width + 1.0))
        by0, by1 = math.floor(max(v - ey - 1.5, -1.0)), math.floor(min(v + ey + 0.5, height + 1.0))
        if bx1 < 0 or by1 < 0 or bx0 >= width or by0 >= height:
            continue
        tx0 = max(tx0, max(bx0, 0) // TILE)
        tx1 = min(tx1, min(bx1, width - 1) // TILE + 1)
        ty0 = max(ty0, max(by0, 0) // TILE)
        ty1 = min(ty1, min(by1, height - 1) // TILE + 1)
        if tx1 <= tx0 or ty1 <= ty0:
            continue
        inv = 1.0 / det
        conic_N3[i, 0], conic_N3[i, 1], conic_N3[i, 2] = c * inv, -b * inv, a * inv
        xy_N2[i, 0], xy_N2[i, 1] = u, v
        depth_N[i] = pz
        rect_N4[i, 0], rect_N4[i, 1], rect_N4[i, 2], rect_N4[i, 3] = tx0, ty0, tx1, ty1
        # view-dependent colour
        dx, dy, dz = mx - cam0, my - cam1, mz - cam2
        nrm = math.sqrt(dx * dx + dy * dy + dz * dz)
        if nrm > 0.0:
            dx, dy, dz = dx / nrm, dy / nrm, dz / nrm
        basis = np.empty(16)
        _sh_basis(dx, dy, dz, k, basis)
        for ch in range(3):
            acc = 0.0
            for j in range(k):
                acc += basis[j] * sh_NK3[i, j, ch]
            rgb_N3[i, ch] = max(acc + 0.5, 0.0)


@njit(cache=True)
def argsort_positive(values_M):
    """Stable argsort (int64) of positive float32 values: an LSD radix sort on their bits, 2 x 16 bits.

    For positive IEEE floats the bit patterns, read as integers, sort like the values.
    """
    keys = values_M.view(np.uint32)
    m = keys.shape[0]
    order = np.arange(m)
    tmp = np.empty(m, np.int64)
    for shift in (0, 16):
        counts = np.zeros(65537, np.int64)
        for i in range(m):
            counts[((keys[order[i]] >> shift) & 0xFFFF) + 1] += 1
        for b in range(65536):
            counts[b + 1] += counts[b]
        for i in range(m):
            digit = (keys[order[i]] >> shift) & 0xFFFF
            tmp[counts[digit]] = order[i]
            counts[digit] += 1
        order, tmp = tmp, order
    return order


@njit(cache=True)
def bin_tiles(order_M, rect_M4, tiles_x, tiles_y):
    """Per-tile lists of Gaussians in depth order: (offsets (T+1,) i64, ids (I,) i32).

    ``order_M`` holds the kept Gaussians sorted by depth and ``rect_M4`` their tile rectangles in that
    order. A counting sort by tile keeps the depth order inside each tile, as INRIA's (tile, depth) radix
    sort does. Serial: with the rectangles gathered in order it is memory-bound and faster than a
    parallel version on few cores.
    """
    counts = np.zeros(tiles_x * tiles_y + 1, np.int64)
    for m in range(order_M.shape[0]):
        for ty in range(rect_M4[m, 1], rect_M4[m, 3]):
            for tx in range(rect_M4[m, 0], rect_M4[m, 2]):
                counts[ty * tiles_x + tx + 1] += 1
    offsets = np.cumsum(counts)
    ids = np.empty(offsets[-1], np.int32)
    fill = offsets[:-1].copy()
    for m in range(order_M.shape[0]):
        g = order_M[m]
        for ty in range(rect_M4[m, 1], rect_M4[m, 3]):
            for tx in range(rect_M4[m, 0], rect_M4[m, 2]):
                ids[fill[ty * tiles_x + tx]] = g
                fill[ty * tiles_x + tx] += 1
    return offsets, ids


@njit(cache=True, inline="always")
def _footprint(u, v, ca, cb, cc, o, x0, y0, x1, y1):
    """The pixel box [bx0, bx1) x [by0, by1) of a Gaussian's alpha >= 1/255 within the tile [x0, x1) x [y0, y1)
    (the 1-px margin absorbs rounding), and the power below which its alpha is below 1/255 for sure (the exp is
    skipped there): what :func:`composite` and :func:`composite_depth_at` test a pixel against."""
    r2 = 2.0 * math.log(float(o) / ALPHA_MIN)
    det = float(ca) * float(cc) - float(cb) * float(cb)
    ex, ey = 1e30, 1e30  # a conic that underflowed in float32: the whole tile
    if det > 0.0:
        ex, ey = min(math.sqrt(r2 * cc / det), 1e30), min(math.sqrt(r2 * ca / det), 1e30)
    bx0 = int(math.floor(max(u - ex - 1.5, x0)))
    bx1 = int(math.floor(min(u + ex + 0.5, x1 - 1))) + 1
    by0 = int(math.floor(max(v - ey - 1.5, y0)))
    by1 = int(math.floor(min(v + ey + 0.5, y1 - 1))) + 1
    return bx0, bx1, by0, by1, np.float32(-0.5 * r2 - 1e-3)


# fast-math without the no-NaN / no-Inf assumptions, so that overflowing footprints stay well defined
@njit(parallel=True, cache=True, fastmath={"contract", "arcp", "afn", "reassoc", "nsz"})
def composite(offsets_T, ids_I, xy_N2, conic_N3, opac_N, rgb_N3, depth_N, width, height, tiles_x, bg_3,
              rgb_HW3, alpha_HW, depth_acc_HW):
    """Front-to-back alpha compositing, one tile per task (writes the ``*_HW*`` outputs in place)."""
    num_tiles = offsets_T.shape[0] - 1
    alpha_min = np.float32(ALPHA_MIN)
    alpha_max = np.float32(ALPHA_MAX)
    t_min = np.float32(T_MIN)
    half = np.float32(0.5)
    for tile in prange(num_tiles):
        x0 = (tile % tiles_x) * TILE
        y0 = (tile // tiles_x) * TILE
        x1 = min(x0 + TILE, width)
        y1 = min(y0 + TILE, height)
        tw = x1 - x0
        npix = tw * (y1 - y0)
        T = np.ones(npix, np.float32)
        C = np.zeros((npix, 4), np.float32)  # r, g, b, z
        done = np.zeros(npix, np.bool_)
        n_done = 0
        for idx in range(offsets_T[tile], offsets_T[tile + 1]):
            g = ids_I[idx]
            u, v = xy_N2[g, 0], xy_N2[g, 1]
            ca, cb, cc = conic_N3[g, 0], conic_N3[g, 1], conic_N3[g, 2]
            o = opac_N[g]
            bx0, bx1, by0, by1, power_min = _footprint(u, v, ca, cb, cc, o, x0, y0, x1, y1)
            cr, cg, cbl, z = rgb_N3[g, 0], rgb_N3[g, 1], rgb_N3[g, 2], depth_N[g]
            for py in range(by0, by1):
                dy = v - (np.float32(py) + half)
                row = (py - y0) * tw - x0
                for px in range(bx0, bx1):
                    p = row + px
                    if done[p]:
                        continue
                    dx = u - (np.float32(px) + half)
                    power = -half * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
                    if power > 0 or power < power_min:
                        continue
                    alpha = min(alpha_max, o * math.exp(power))
                    if alpha < alpha_min:
                        continue
                    t_next = T[p] * (np.float32(1.0) - alpha)
                    if t_next < t_min:
                        done[p] = True
                        n_done += 1
                        continue
                    wgt = alpha * T[p]
                    C[p, 0] += cr * wgt
                    C[p, 1] += cg * wgt
                    C[p, 2] += cbl * wgt
                    C[p, 3] += z * wgt
                    T[p] = t_next
            if n_done == npix:
                break
        for py in range(y0, y1):
            for px in range(x0, x1):
                p = (py - y0) * tw + (px - x0)
                t = T[p]
                rgb_HW3[py, px, 0] = C[p, 0] + t * bg_3[0]
                rgb_HW3[py, px, 1] = C[p, 1] + t * bg_3[1]
                rgb_HW3[py, px, 2] = C[p, 2] + t * bg_3[2]
                alpha_HW[py, px] = np.float32(1.0) - t
                depth_acc_HW[py, px] = C[p, 3]


@njit(parallel=True, cache=True, fastmath={"contract", "arcp", "afn", "reassoc", "nsz"})
def composite_depth_at(offsets_T, ids_I, xy_N2, conic_N3, opac_N, depth_N, width, height, tiles_x, qstart_T,
                       qpix_Q2, alpha_Q, depth_acc_Q):
    """:func:`composite`'s alpha and accumulated depth at some pixels only: ``qpix_Q2`` (x, y), grouped by tile
    (tile t's are rows ``qstart_T[t]:qstart_T[t + 1]``). Each pixel goes through the same Gaussians, tests and
    arithmetic as in :func:`composite`, so that its values are that render's to a unit in the last place (the
    compiler vectorises the exp of the full render's rows; writes the ``*_Q`` outputs)."""
    num_tiles = offsets_T.shape[0] - 1
    alpha_min = np.float32(ALPHA_MIN)
    alpha_max = np.float32(ALPHA_MAX)
    t_min = np.float32(T_MIN)
    half = np.float32(0.5)
    for tile in prange(num_tiles):
        q0, q1 = qstart_T[tile], qstart_T[tile + 1]
        n = q1 - q0
        if n == 0:
            continue
        x0 = (tile % tiles_x) * TILE
        y0 = (tile // tiles_x) * TILE
        x1 = min(x0 + TILE, width)
        y1 = min(y0 + TILE, height)
        T = np.ones(n, np.float32)
        Cz = np.zeros(n, np.float32)
        done = np.zeros(n, np.bool_)
        n_done = 0
        for idx in range(offsets_T[tile], offsets_T[tile + 1]):
            g = ids_I[idx]
            u, v = xy_N2[g, 0], xy_N2[g, 1]
            ca, cb, cc = conic_N3[g, 0], conic_N3[g, 1], conic_N3[g, 2]
            o = opac_N[g]
            bx0, bx1, by0, by1, power_min = _footprint(u, v, ca, cb, cc, o, x0, y0, x1, y1)
            z = depth_N[g]
            for q in range(n):
                if done[q]:
                    continue
                px, py = qpix_Q2[q0 + q, 0], qpix_Q2[q0 + q, 1]
                if px < bx0 or px >= bx1 or py < by0 or py >= by1:
                    continue
                dy = v - (np.float32(py) + half)
                dx = u - (np.float32(px) + half)
                power = -half * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
                if power > 0 or power < power_min:
                    continue
                alpha = min(alpha_max, o * math.exp(power))
                if alpha < alpha_min:
                    continue
                t_next = T[q] * (np.float32(1.0) - alpha)
                if t_next < t_min:
                    done[q] = True
                    n_done += 1
                    continue
                wgt = alpha * T[q]
                Cz[q] += z * wgt
                T[q] = t_next
            if n_done == n:
                break
        for q in range(n):
            alpha_Q[q0 + q] = np.float32(1.0) - T[q]
            depth_acc_Q[q0 + q] = Cz[q]
