#!/usr/bin/env python3
"""How far GS-CPR (``gsvisloc refine``) brings a pose back: each held-out view's true pose moved by a known
error, refined, and scored, for one or more refine settings side by side.

    python3 scripts/research/refine_basin.py SCENE_DIR --out DIR [--errors 0.05:2,0.10:4] [--set max_depth_spread=0,0.02]

SCENE_DIR is a scene as ``scripts/user_scene.py`` writes it (``scene.ply``, ``images/``,
``queries_with_intrinsics.txt``, ``gt_test.txt``). Each ``--errors`` item ``T:R`` moves every true pose by T
scene units (the camera centre, in a random direction) and R degrees (about a random axis), drawn once per view
and level from ``--seed``; every refine setting starts from the same poses. ``--set KEY=V1,V2`` names a
``RefineConfig`` field and its values (one run per value; the other fields keep their defaults). Prints, per
level and value, the refined median errors, the recall within 5 cm/5 deg (0.05 scene units) and within 1 cm/1
deg, and the views whose centre refine left further off than it started; ``DIR/summary.json`` has the per-view errors.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def perturb(cam_from_world_34: np.ndarray, shift: float, deg: float, rng: np.random.Generator) -> np.ndarray:
    """The pose with its camera centre moved by ``shift`` and its orientation turned by ``deg`` (both exact)."""
    R, t = cam_from_world_34[:, :3], cam_from_world_34[:, 3]
    centre = -R.T @ t
    u, axis = rng.normal(size=3), rng.normal(size=3)
    from stages.geometry import rotmat_from_wxyz

    half = np.deg2rad(deg) / 2
    R2 = rotmat_from_wxyz([np.cos(half), *(np.sin(half) * axis / np.linalg.norm(axis))]) @ R
    c2 = centre + shift * u / np.linalg.norm(u)
    return np.c_[R2, -R2 @ c2]


def parse_errors(text: str) -> list[tuple[float, float]]:
    try:
        levels = [(float(t), float(r)) for t, r in (item.split(":") for item in text.split(",") if item.strip())]
    except ValueError:
        raise SystemExit(f"--errors: {text!r} is not a list of T:R items (scene units : degrees)") from None
    if not levels or any(t < 0 or r < 0 for t, r in levels):
        raise SystemExit(f"--errors: {text!r} needs at least one T:R with T, R >= 0")
    return levels


def parse_set(text: str | None) -> tuple[str | None, list]:
    from stages.refine import RefineConfig

    if not text:
        return None, [None]
    key, _, values = text.partition("=")
    fields = {f.name: f for f in dataclasses.fields(RefineConfig)}
    if key not in fields or not values:
        raise SystemExit(f"--set: {text!r} is not KEY=V1,V2 with KEY one of {', '.join(fields)}")
    kind = type(getattr(RefineConfig(), key))
    if kind not in (int, float, str):
        raise SystemExit(f"--set: {key} is not a number or a word (it is a {kind.__name__})")
    try:
        return key, [kind(v) for v in values.split(",")]
    except ValueError:
        raise SystemExit(f"--set: {values!r} are not values of {key} ({kind.__name__})") from None


def basin(scene: Path, out: Path, levels: list[tuple[float, float]], key: str | None, values: list,
          seed: int = 0, limit: int | None = None, quiet: bool = True) -> dict:
    from stages.evaluate import load_gt, pose_errors
    from stages.geometry import rigid_from_matrix, write_poses
    from stages.pnp import read_results
    from stages.refine import RefineConfig, run

    gt = load_gt(scene / "gt_test.txt")
    names = sorted(gt)[:limit] if limit else sorted(gt)
    wanted = set(names)
    queries = [line for line in (scene / "queries_with_intrinsics.txt").read_text().splitlines()
               if line.split(" ", 1)[0] in wanted]
    out.mkdir(parents=True, exist_ok=True)
    (out / "queries.txt").write_text("\n".join(queries) + "\n")
    rng = np.random.default_rng(seed)
    result = {"scene": str(scene), "seed": seed, "key": key, "levels": []}
    for shift, deg in levels:
        start = {n: perturb(gt[n], shift, deg, rng) for n in names}
        tag = f"t{shift:g}_r{deg:g}"
        write_poses(out / f"{tag}_start.txt", {n: rigid_from_matrix(M) for n, M in start.items()})
        level = {"shift": shift, "deg": deg, "runs": []}
        for value in values:
            cfg = RefineConfig(**({key: value} if key else {}))
            h5 = out / f"{tag}_{key or 'default'}_{value}.h5"
            run(cfg, out / f"{tag}_start.txt", scene / "scene.ply", scene / "images", h5, out / "queries.txt",
                overwrite=True)
            res = read_results(h5)
            errs = {n: (pose_errors(res[n]["cam_from_world"], gt[n]) if res[n]["cam_from_world"] is not None
                        else (np.inf, np.inf)) for n in names}
            e = np.array([errs[n] for n in names], float)
            worse = [n for n in names if errs[n][0] > shift]  # the centre moved further off than it started
            level["runs"].append({
                "value": value, "median_t": float(np.median(e[:, 0])), "median_r_deg": float(np.median(e[:, 1])),
                "recall_5cm_5deg": float(np.mean((e[:, 0] < 0.05) & (e[:, 1] < 5))),
                "recall_1cm_1deg": float(np.mean((e[:, 0] < 0.01) & (e[:, 1] < 1))),
                "worse": worse, "per_view": {n: [float(v) for v in errs[n]] for n in names}})
        result["levels"].append(level)
    (out / "summary.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scene", type=Path, help="a scene folder as scripts/user_scene.py writes it")
    ap.add_argument("--out", type=Path, required=True, help="folder for the start poses, refined.h5 files, summary")
    ap.add_argument("--errors", default="0.05:2,0.10:4", help="T:R items: scene units and degrees (default %(default)s)")
    ap.add_argument("--set", dest="set_", default=None, help="KEY=V1,V2: a RefineConfig field and its values")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--limit", type=int, default=None, help="only the first N held-out views (sorted by name)")
    a = ap.parse_args()
    key, values = parse_set(a.set_)
    res = basin(a.scene, a.out, parse_errors(a.errors), key, values, a.seed, a.limit)
    print(f"{a.scene}: {len(res['levels'][0]['runs'][0]['per_view'])} views; refined (x 100 scene units: cm of a "
          "metric scene)")
    for level in res["levels"]:
        for r in level["runs"]:
            label = f"{key}={r['value']}" if key else "default"
            print(f"  start {100 * level['shift']:g} cm / {level['deg']:g} deg, {label:<24} median "
                  f"{100 * r['median_t']:.2f} cm / {r['median_r_deg']:.2f} deg, {100 * r['recall_5cm_5deg']:.0f}% "
                  f"within 5 cm/5 deg, {100 * r['recall_1cm_1deg']:.0f}% within 1 cm/1 deg; left worse: "
                  f"{len(r['worse'])}")


if __name__ == "__main__":
    main()
