#!/usr/bin/env python3
"""What holds a PnP pose back: a localize output's matches and PnP poses measured against the ground truth.

    python3 scripts/research/pnp_anatomy.py RUN_OUT --gt SCENE/gt_test.txt [--correct-px 8] [--score-cuts 0.1,0.25]
                                   [--json out.json]

RUN_OUT is a folder with ``matches.h5`` and ``poses.h5`` (``gsvisloc localize -o RUN_OUT``, or a learning curve's
``stepN`` folder). Under each query's true pose (its camera model, distortion included) it reports:

- the matches' reprojection errors (the share in 0-2, 2-4, 4-8, 8-16, 16-32, 32-64, > 64 px; a point behind the
  camera counts as > 64), for all the matches and for PnP's inliers (of the queries PnP posed);
- how well the coarse score tells correct matches (within ``--correct-px``) from the rest (ROC AUC, the mean
  over the queries);
- the pose PnP gives on oracle subsets: only the correct matches, the score's top half, the correct matches of
  the score's top half, as many correct matches drawn at random (a control: what the top half costs beyond
  its count), and all matches again (the same RANSAC settings as ``gsvisloc pnp``, one threshold);
  with ``--score-cuts``, also each view's matches less its lowest-scored share (a per-view score cut: what a
  threshold on the coarse score would leave PnP, without choosing one threshold for all views);
- per quarter of each view's matches by score (best first): the share correct and the median depth under the
  true pose (in scene units): whether the score ranks by where a point lies as much as by whether it is right;
- how far the estimated pose moves the inliers' projections from the true ones (median, px): a pose error that
  moves them by about a pixel is one the matches cannot pin.

Pose errors as ``gsvisloc evaluate`` counts them (centre distance in scene units, printed as cm of a metric
scene, and rotation angle); the recall is within 0.05 scene units and 5 degrees.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

BINS = (0, 2, 4, 8, 16, 32, 64, np.inf)


def auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(a positive scores above a negative), ties counted half (Mann-Whitney U / (n_pos n_neg))."""
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    allv = np.concatenate([pos, neg])
    order = np.argsort(allv, kind="mergesort")
    ranks = np.empty(len(allv))
    sv = allv[order]
    # average ranks of ties
    _, first, counts = np.unique(sv, return_index=True, return_counts=True)
    avg = first + (counts - 1) / 2.0 + 1.0
    ranks[order] = np.repeat(avg, counts)
    u = ranks[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2.0
    return float(u / (len(pos) * len(neg)))


def cut_key(share: float) -> str:
    """The subset name of a per-view score cut: ``drop_lowest_10pct`` for 0.1."""
    return f"drop_lowest_{100 * share:g}pct"


def analyse(run_out: Path, gt_path: Path, correct_px: float = 8.0, max_error: float | None = None,
            score_cuts: tuple[float, ...] = ()) -> dict:
    from stages.artifacts import open_h5, query_datasets, query_names
    from stages.evaluate import load_gt, pose_errors
    from stages.geometry import parse_camera
    from stages.geometry.cameras import project
    from stages.pnp import DEFAULT_MAX_ERROR, PnPConfig, auto_max_error, read_results, solve

    gt = load_gt(gt_path)
    poses = read_results(run_out / "poses.h5")
    errs_all, errs_inl, aucs, shifts, thresholds = [], [], [], [], []
    for share in score_cuts:
        if not 0 < share < 1:
            raise SystemExit(f"--score-cuts: {share:g} is not a share between 0 and 1")
    subsets = ("all", "correct", "score_top_half", "correct_in_top_half", "correct_random_as_many") + \
        tuple(cut_key(c) for c in score_cuts)
    rng = np.random.default_rng(0)
    quarter_rows = []  # per match: score quarter (0 = best), correct, depth under the true pose
    pose = {k: [] for k in subsets}
    kept = {k: [0, 0] for k in subsets}  # matches PnP was given, correct ones among them
    with open_h5(run_out / "matches.h5", "matches") as f, open_h5(run_out / "poses.h5", "poses") as pf:
        cfg = json.loads(f.attrs["config"])
        for name in query_names(f):
            if name not in gt or name not in poses:
                continue
            g = query_datasets(f, name, "matches", run_out / "matches.h5")
            kp, X, sc = g["keypoints"][...].astype(np.float64), g["points3D"][...].astype(np.float64), g["scores"][...]
            cam = parse_camera(str(g.attrs["camera"]))
            pg = query_datasets(pf, name, "poses", run_out / "poses.h5")
            if max_error is not None:
                threshold = max_error
            elif "max_error" in pg.attrs:  # what pnp used for this query
                threshold = float(pg.attrs["max_error"])
            elif "network_size" in g.attrs and "image_size" in g.attrs:  # as pnp's auto value
                (w, h), (wn, hn) = g.attrs["image_size"], g.attrs["network_size"]
                threshold = auto_max_error(cfg.get("model", {}), (w / wn, h / hn))
            else:
                threshold = DEFAULT_MAX_ERROR
            thresholds.append(threshold)
            uv, front = project(cam, gt[name], X)
            err = np.linalg.norm(uv - kp, axis=1)
            err = np.where(front & np.isfinite(err), err, np.inf)  # behind the camera or off the model: wrong
            ok = err <= correct_px
            errs_all.append(err)
            inl = pg["inlier_mask"][...].astype(bool)
            if len(inl) != len(err):
                raise SystemExit(f"{name}: poses.h5 has {len(inl)} inlier flags for {len(err)} matches: it was "
                                 "made from another matches.h5")
            est = poses[name]["cam_from_world"]
            if est is not None:
                errs_inl.append(err[inl])
                uve, _ = project(cam, est, X[inl])
                d = np.linalg.norm(uve - uv[inl], axis=1)
                shifts.append(float(np.median(d[np.isfinite(d)])) if np.isfinite(d).any() else float("nan"))
            aucs.append(auc(sc[ok], sc[~ok]))
            order = np.argsort(-sc, kind="stable")  # best first

            def best(n):
                m = np.zeros(len(sc), bool)
                m[order[:n]] = True
                return m

            top = best(len(sc) // 2)
            rand = np.zeros(len(sc), bool)
            rand[rng.choice(np.flatnonzero(ok), int((ok & top).sum()), replace=False)] = True
            rank = np.empty(len(sc))
            rank[order] = np.arange(len(sc))
            depth = X @ gt[name][:, :3].T[:, 2] + gt[name][2, 3]
            quarter_rows.append(np.c_[np.minimum(4 * rank // max(len(sc), 1), 3), ok, depth])
            cuts = [(cut_key(c), best(len(sc) - int(np.floor(c * len(sc))))) for c in score_cuts]
            for key, m in [("all", np.ones(len(sc), bool)), ("correct", ok), ("score_top_half", top),
                           ("correct_in_top_half", ok & top), ("correct_random_as_many", rand)] + cuts:
                kept[key][0] += int(m.sum())
                kept[key][1] += int((m & ok).sum())
                r = solve(kp[m], X[m], cam, PnPConfig(max_error=threshold))
                pose[key].append(pose_errors(r.cam_from_world, gt[name]) if r.success else (np.inf, np.inf))
    if not errs_all:
        raise SystemExit(f"{run_out}: no query of matches.h5 has ground truth in {gt_path}")
    ea, ei = np.concatenate(errs_all), np.concatenate(errs_inl) if errs_inl else np.zeros(0)

    qr = np.concatenate(quarter_rows)
    quarters = [{"correct_share": float(qr[qr[:, 0] == i, 1].mean()), "median_depth": float(np.median(qr[qr[:, 0] == i, 2]))}
                if (qr[:, 0] == i).any() else {"correct_share": float("nan"), "median_depth": float("nan")}
                for i in range(4)]

    def hist(e):
        return [round(float(v), 4) for v in np.histogram(e, BINS)[0] / max(len(e), 1)]

    def summary(rows, key):
        a = np.array(rows, float)
        n, good = kept[key]
        return {"median_t": float(np.median(a[:, 0])), "median_r_deg": float(np.median(a[:, 1])),
                "recall_5cm_5deg": float(np.mean((a[:, 0] < 0.05) & (a[:, 1] < 5))), "queries": len(a),
                "matches": n, "correct_share": good / n if n else float("nan")}

    return {"queries": len(errs_all), "threshold_px": float(np.median(thresholds)),
            "posed_queries": len(errs_inl), "correct_px": correct_px,
            "bins_px": [str(b) for b in BINS], "error_share_all": hist(ea), "error_share_inliers": hist(ei),
            "correct_share_all": float(np.mean(ea <= correct_px)),
            "correct_share_inliers": float(np.mean(ei <= correct_px)) if len(ei) else float("nan"),
            "score_auc_mean_per_query": float(np.nanmean(aucs)),
"score_quarters": quarters,
            "median_inlier_shift_px": float(np.nanmedian(shifts)) if shifts else float("nan"),
            "pnp": {k: summary(v, k) for k, v in pose.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_out", type=Path, help="a folder with matches.h5 and poses.h5")
    ap.add_argument("--gt", type=Path, required=True, help="ground truth (hloc poses file, COLMAP model, transforms.json)")
    ap.add_argument("--correct-px", type=float, default=8.0, help="a match within this many original pixels is correct")
    ap.add_argument("--max-error", type=float, default=None,
                    help="RANSAC threshold for the subsets, original px (default: the one pnp used per query)")
    ap.add_argument("--score-cuts", default="",
                    help="comma-separated shares (e.g. 0.1,0.25): PnP again on each view's matches less its "
                         "lowest-scored share")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    try:
        cuts = tuple(float(v) for v in a.score_cuts.split(",") if v.strip())
    except ValueError:
        ap.error(f"--score-cuts: {a.score_cuts!r} is not a comma-separated list of numbers")
    res = analyse(a.run_out, a.gt, a.correct_px, a.max_error, cuts)
    print(f"{res['queries']} queries ({res['posed_queries']} posed by PnP); RANSAC threshold {res['threshold_px']:.1f} px "
          f"(median); correct: within {a.correct_px:g} px")
    print("reprojection error bins (px):  " + "  ".join(f"{lo}-{hi}" for lo, hi in zip(BINS[:-1], BINS[1:])))
    print("  all matches  " + "  ".join(f"{100 * v:.1f}%" for v in res["error_share_all"]))
    print("  PnP inliers  " + "  ".join(f"{100 * v:.1f}%" for v in res["error_share_inliers"]))
    print(f"correct: {100 * res['correct_share_all']:.1f}% of matches, {100 * res['correct_share_inliers']:.1f}% of inliers; "
          f"score ROC AUC {res['score_auc_mean_per_query']:.3f} (mean per query)")
    print("per score quarter (best first): correct " + ", ".join(f"{100 * q['correct_share']:.1f}%" for q in res["score_quarters"])
          + "; median depth " + ", ".join(f"{q['median_depth']:.2f}" for q in res["score_quarters"]))
    print(f"the estimated pose moves the inliers' projections by {res['median_inlier_shift_px']:.2f} px (median)")
    print("PnP (centre error x 100 in scene units: cm of a metric scene; recall within 0.05 units and 5 deg):")
    for k, s in res["pnp"].items():
        print(f"  on {k:<22} median {100 * s['median_t']:.2f} / {s['median_r_deg']:.2f} deg, "
              f"{100 * s['recall_5cm_5deg']:.0f}% within 5 cm/5 deg ({s['matches']:,} matches, "
              f"{100 * s['correct_share']:.1f}% correct)")
    if a.json:
        a.json.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
