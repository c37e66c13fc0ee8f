#!/usr/bin/env python3
"""Query views of a real 3DGS object: render posed views on an orbit around it and write a scene folder
that `gsvisloc localize` and scripts/eval_unseen.py read (scene.ply, images/test/*.png,
queries_with_intrinsics.txt, gt_test.txt).

    python3 scripts/orbit_views.py ../shared/data/real-3dgs/guitar/guitar.ply --out runs/guitar_views
    python3 scripts/eval_unseen.py runs/guitar_views --out runs/eval_guitar

The orbit circles the centre of the Gaussians with sigmoid(opacity) >= 0.9 (the middle of their 2-98th
percentile box) about the given up axis, at --distance (default: 2x the 90th-percentile radius of those
Gaussians), with elevations drawn in [--min-elevation, --max-elevation] degrees and azimuths evenly spread
over --azimuth-range; seeded, so a rerun writes the same views. Views where less than --min-coverage of the
image is covered are skipped.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ply", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--views", type=int, default=12)
    p.add_argument("--up", default="0,-1,0", help="World up axis 'x,y,z' (default -y: COLMAP-made scenes).")
    p.add_argument("--distance", type=float, default=None)
    p.add_argument("--min-elevation", type=float, default=0.0)
    p.add_argument("--max-elevation", type=float, default=30.0)
    p.add_argument("--azimuth-range", type=float, default=360.0, help="Degrees of the orbit covered.")
    p.add_argument("--camera", default="PINHOLE 640 480 525 525 320 240")
    p.add_argument("--min-coverage", type=float, default=0.05)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()

    from stages.gaussians import load_gaussians
    from stages.geometry import parse_camera, rigid_from_matrix, write_poses, write_queries
    from stages.raster.views import RenderConfig, render_to_files
    from stages.synthlib.paths import look_at

    g = load_gaussians(a.ply)
    means = g.means_N3[np.isfinite(g.means_N3).all(1) & (g.opacities_N >= 0.9)]
    centre = (np.percentile(means, 2, 0) + np.percentile(means, 98, 0)) / 2  # the middle of the object's box
    radius = float(np.percentile(np.linalg.norm(means - centre, axis=1), 90))
    dist = a.distance or 2.0 * radius
    up = np.array([float(v) for v in a.up.split(",")])
    up /= np.linalg.norm(up)
    e1 = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    rng = np.random.default_rng(a.seed)
    cam = parse_camera(a.camera)
    (a.out / "images" / "test").mkdir(parents=True, exist_ok=True)
    scene = a.out / "scene.ply"
    if not scene.exists():
        os.symlink(a.ply.resolve(), scene)
    poses, queries = {}, {}
    az0 = rng.uniform(0, 360)
    for k in range(a.views):
        az = np.radians(az0 + a.azimuth_range * k / a.views)
        el = np.radians(rng.uniform(a.min_elevation, a.max_elevation))
        C = centre + dist * (np.cos(el) * (np.cos(az) * e1 + np.sin(az) * e2) + np.sin(el) * up)
        target = centre + rng.normal(0, 0.05 * radius, 3)
        R = look_at(C, target, up=up)
        pose = np.c_[R, -R @ C]
        name = f"test/{k:03d}.png"
        rec = render_to_files(RenderConfig(), g, cam, pose, a.out / "images" / name)
        if rec["coverage"] < a.min_coverage:
            (a.out / "images" / name).unlink()
            print(f"{name}: coverage {rec['coverage']:.3f}, skipped")
            continue
        poses[name], queries[name] = rigid_from_matrix(pose), cam
        print(f"{name}: azimuth {np.degrees(az) % 360:.0f}°, elevation {np.degrees(el):.0f}°, "
              f"coverage {rec['coverage']:.2f}")
    write_poses(a.out / "gt_test.txt", poses)
    write_queries(a.out / "queries_with_intrinsics.txt", queries)
    print(f"{len(poses)} views in {a.out} (centre {np.round(centre, 3).tolist()}, distance {dist:.3f})")


if __name__ == "__main__":
    main()
