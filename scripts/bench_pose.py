"""Benchmark cases ``pnp``, ``pnp-visibility``, ``refine`` and ``render-map`` (registered by scripts/bench.py).

pnp: 2,000 matches (30% outliers, 1 px noise) of a room-sized scene, our LO-RANSAC + refinement (pycolmap)
against ``cv2.solvePnPRansac`` (+ ``cv2.solvePnPRefineLM`` on its inliers) on the same matches.
pnp-visibility: ``pnp --scene``'s re-solve (depth renders at 640x480 + PnP again) against PnP on every match, on a
300K-Gaussian synth room: 300 matches of points on the surface a test view shows, 150 of points hidden behind it
whose keypoints are 3 px off (as a network matches points the view does not see).
refine: one GS-CPR iteration (render 640x480, SIFT both images, lift, PnP) on the same room.
render-map: the training-free map built on a 300K-Gaussian room (cameras + sampled views, and the .ply alone),
and one query matched against it.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np


def _problem(seed: int, n: int = 2000):
    from stages.geometry import parse_camera, rigid_from_wxyz_t

    rng = np.random.default_rng(seed)
    cam = parse_camera("PINHOLE 640 480 525 525 320 240")
    gt = rigid_from_wxyz_t(rng.normal(size=4), rng.normal(size=3))
    uv = rng.uniform([0, 0], [640, 480], (n, 2))
    Xc = np.c_[cam.cam_from_img(uv), np.ones(n)] * rng.uniform(1, 4, (n, 1))
    M = gt.matrix()
    X = (Xc - M[:, 3]) @ M[:, :3]
    uv = uv + rng.normal(0, 1.0, uv.shape)
    n_out = int(0.3 * n)
    uv[:n_out] = rng.uniform([0, 0], [640, 480], (n_out, 2))
    return cam, M, uv, X


def bench_pnp(args) -> str:
    import cv2

    from stages.evaluate import pose_errors
    from stages.pnp import PnPConfig, solve

    rows = []
    ours_t, cv_t, ours_e, cv_e = [], [], [], []
    for seed in range(args.repeat * 3):
        cam, M, uv, X = _problem(seed)
        t = time.perf_counter()
        r = solve(uv, X, cam, PnPConfig())
        ours_t.append(time.perf_counter() - t)
        ours_e.append(pose_errors(r.cam_from_world, M))
        K = cam.calibration_matrix()
        pts = (uv - 0.5).astype(np.float64)  # OpenCV: pixel centres at integers
        t = time.perf_counter()
        ok, rvec, tvec, inl = cv2.solvePnPRansac(X, pts, K, None, iterationsCount=10000, reprojectionError=8.0,
                                                 confidence=0.99999, flags=cv2.SOLVEPNP_EPNP)
        if ok and inl is not None:
            rvec, tvec = cv2.solvePnPRefineLM(X[inl[:, 0]], pts[inl[:, 0]], K, None, rvec, tvec)
        cv_t.append(time.perf_counter() - t)
        R = cv2.Rodrigues(rvec)[0]
        cv_e.append(pose_errors(np.c_[R, tvec.ravel()], M) if ok else (np.inf, np.inf))
    for label, ts, es in (("gsvisloc pnp (pycolmap LO-RANSAC + refinement)", ours_t, ours_e),
                          ("cv2.solvePnPRansac (EPnP) + solvePnPRefineLM", cv_t, cv_e)):
        e = np.array(es)
        rows.append(f"| {label} | {1000 * np.median(ts):.1f} ms | {100 * np.median(e[:, 0]):.3f} cm | "
                    f"{np.median(e[:, 1]):.4f}° | {100 * e[:, 0].max():.3f} cm |")
    return "\n".join([f"### pnp: 2,000 matches, 30% outliers, 1 px noise, points 1-4 m away ({len(ours_t)} problems)",
                      "", "| solver | median time | median position error | median rotation error | worst position |",
                      "|---|---|---|---|---|", *rows])


def _room(d: str) -> Path:
    from stages import synth

    out = Path(d) / "room"
    synth.run(synth.preset("default", num_gaussians=300_000, num_train=1, num_test=4), out)
    return out


def hidden_problem(depth_HW: np.ndarray, cam, M: np.ndarray, rng, n_seen: int = 300, n_hidden: int = 150,
                   shift_px: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Matches of a view whose z-depth render is ``depth_HW`` (camera ``cam`` at ``M``): -> keypoints (N, 2) and
    world points (N, 3). The first ``n_seen`` points lie on the surface the render shows (keypoints at their
    projection + 1 px noise); the other ``n_hidden`` are 1.5x deeper on the same rays, hidden behind it, with their
    keypoints all ``shift_px`` to the right: consistent enough with the true pose to stay RANSAC inliers and pull
    the pose off, as a network's matches of points the view does not see. (tests/test_pnp_evaluate.py uses it too.)"""
    from stages.raster import camera_intrinsics

    K, _, _, _ = camera_intrinsics(cam)
    n = n_seen + n_hidden
    vv, uu = np.nonzero(depth_HW > 0)
    pick = rng.choice(len(uu), n, replace=False)
    u, v = uu[pick] + 0.5, vv[pick] + 0.5  # pixel centres
    Xc = np.c_[(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(n)] * depth_HW[vv[pick], uu[pick], None]
    Xc[n_seen:] *= 1.5
    X = (Xc - M[:, 3]) @ M[:, :3]
    kp = np.c_[u, v] + rng.normal(0, 1.0, (n, 2))
    kp[n_seen:, 0] += shift_px
    return kp, X


def bench_pnp_visibility(args) -> str:
    from stages.evaluate import pose_errors
    from stages.gaussians import load_gaussians
    from stages.geometry import read_poses, read_queries
    from stages.pnp import PnPConfig, solve, solve_visible
    from stages.raster import render

    cfg = PnPConfig(max_error=8.0)
    t_plain, t_vis, e_plain, e_vis = [], [], [], []
    with tempfile.TemporaryDirectory() as d:
        out = _room(d)
        g = load_gaussians(out / "scene.ply")
        cams = read_queries(out / "queries_with_intrinsics.txt")
        for name, pose in read_poses(out / "gt_test.txt").items():
            cam, M = cams[name], np.asarray(pose.matrix())
            depth = render(g, cam, M).depth_HW  # also the warm-up of the renderer's numba kernels
            for seed in range(args.repeat):
                kp, X = hidden_problem(depth, cam, M, np.random.default_rng(seed))
                for fn, ts, es in ((lambda: solve(kp, X, cam, cfg), t_plain, e_plain),
                                   (lambda: solve_visible(kp, X, cam, cfg, g), t_vis, e_vis)):
                    t = time.perf_counter()
                    r = fn()
                    ts.append(time.perf_counter() - t)
                    es.append(pose_errors(r.cam_from_world, M) if r.success else (np.inf, np.inf))
        n = len(g)
    rows = []
    vis = f"visibility re-solve, {cfg.visibility_passes} passes (depth render + PnP each)"
    for label, ts, es in (("PnP on every match", t_plain, e_plain), (vis, t_vis, e_vis)):
        e = np.array(es)
        rows.append(f"| {label} | {1000 * np.median(ts):.0f} ms | {100 * np.median(e[:, 0]):.2f} cm | "
                    f"{np.median(e[:, 1]):.3f}° |")
    return "\n".join([f"### pnp-visibility: 450 matches (150 of hidden points), 640x480, {n:,} Gaussians "
                      f"({len(t_vis)} problems)", "",
                      "| solver | median time | median position error | median rotation error |", "|---|---|---|---|",
                      *rows])


def bench_refine(args) -> str:
    from stages.gaussians import load_gaussians
    from stages.geometry import read_poses, read_queries
    from stages.images import read_rgb
    from stages.matchers import get_matcher
    from stages.refine import RefineConfig, refine_query

    with tempfile.TemporaryDirectory() as d:
        out = _room(d)
        g = load_gaussians(out / "scene.ply")
        gt = read_poses(out / "gt_test.txt")
        cams = read_queries(out / "queries_with_intrinsics.txt")
        matcher = get_matcher("sift")
        cfg = RefineConfig(iterations=1)
        times = []
        for i, (name, r) in enumerate(gt.items()):
            M = np.asarray(r.matrix())
            M[:, 3] += [0.03, -0.02, 0.02]  # a few cm off
            rgb = read_rgb(out / "images" / name)
            refine_query(g, rgb, cams[name], M, cfg, matcher)  # warm-up (numba, SIFT)
            t = time.perf_counter()
            refine_query(g, rgb, cams[name], M, cfg, matcher)
            times.append(time.perf_counter() - t)
        n = len(g)
    t = float(np.median(times))
    return "\n".join([f"### refine: one GS-CPR iteration, 640x480, {n:,} Gaussians (synth room)", "",
                      "| measure | value | target | holds |", "|---|---|---|---|",
                      f"| render + SIFT on both images + lift + PnP (median of {len(times)} views) | {t:.2f} s | "
                      f"<= 1.5 s | {'yes' if t <= 1.5 else 'NO'} |"])


def bench_render_map(args) -> str:
    """The render map's build on a 300K-Gaussian synth room (its 150 mapping cameras
    plus the default 300 sampled views; and from the .ply alone, 150 sampled views), its peak memory, and the
    matching of one query (SIFT + retrieval + ratio test) against it."""
    import resource

    from stages import render_map, synth
    from stages.geometry import read_queries
    from stages.images import read_rgb
    from stages.matchers.sift import SiftMatcher

    rows = []
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "room"
        synth.run(synth.preset("default", num_gaussians=300_000, num_train=150, num_test=4), out)
        n = sum(1 for _ in open(out / "gt_train.txt"))
        for label, scene, extra in ((f"{n} mapping cameras + 300 sampled", out, 300),
                                    ("the .ply alone: 150 sampled views", out / "scene.ply", 300)):
            t = time.perf_counter()
            path = render_map.build(render_map.RenderMapConfig(extra_views=extra), scene, Path(d) / f"{extra}{len(rows)}.h5")
            wall = time.perf_counter() - t
            s = render_map.summary(path)
            rows.append(f"| build: {label} | {s['num_views']} views, {s['num_points']:,} points | {wall:.1f} s | "
                        f"<= 120 s | {'yes' if wall <= 120 else 'NO'} |")
        m = render_map.load_map(path)
        index = render_map.MapIndex(m)
        cfg = render_map.RenderMatchConfig()
        sift = SiftMatcher(max_keypoints=cfg.max_keypoints)
        times = []
        for name in read_queries(out / "queries_with_intrinsics.txt"):
            rgb = read_rgb(out / "images" / name)
            for _ in range(2):  # the first is a warm-up
                t = time.perf_counter()
                _, desc, _ = render_map.query_features(rgb, cfg, sift)
                render_map.match_features(index, desc, cfg)
                dt = time.perf_counter() - t
            times.append(dt)
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rows.append(f"| match one 640x480 query (SIFT, retrieval, ratio test; median of {len(times)}) | against the last "
                f"map | {float(np.median(times)):.2f} s | - | - |")
    return "\n".join(["### render map: build and match, 300K-Gaussian synth room, 640x480 renders", "",
                      f"Peak RSS of the process: {rss:.0f} MB.", "",
                      "| measure | size | time | target | holds |", "|---|---|---|---|---|", *rows])
