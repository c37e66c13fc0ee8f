#!/usr/bin/env python3
"""What the learned matcher gets right, level by level, on a scene's held-out views (no refinement).

    python3 scripts/research/diagnose_matcher.py RUN/last.safetensors --scene room101 [--views 10] [--json out.json]

For each test view (evenly spaced, at most --views), with the ground-truth pose and a depth render:
- the visible scene points and the number of coarse cells they fall in (several points to a cell compete for it);
- fine level on ground-truth cells: median error of the fine expectation against the projected point, beside
  the error of the plain cell centre, and the median heatmap variance (per axis; a uniform 8 px cell is 5.3);
- coarse level: of the mutual nearest neighbours at theta = 0 and at the model's theta_c, the share in the exact
  cell, within one cell and of points not visible in the view (out of it, occluded or off the rendered depth by
  more than 5 %), their median confidence for correct (exact cell) and wrong (> 1 cell off) matches;
  and where the fine level then puts them: the share within 2 and 4 network px of the truth, the median error
  of those in the exact cell and of those one cell off (can the fine window reach a neighbour's point?);
- PnP on the network's matches at the model's theta_c with a few thresholds (network pixels x resize factor):
  median cm / deg and recall at 5 cm / 5 deg; with ``--topk K,...`` also PnP on each point's best cell, the K
  most confident (instead of mutual nearest neighbours);
- the cosine similarity of each visible point to its exact cell, the best of the 8 around it and the best cell
  further away, and how often the exact cell / a neighbour is the point's top cell (``cos``);
- oracle PnP (8 network px), which says what bounds the pose: the ground-truth projections of the visible points
  (``oracle_gt``: the 3D points and the ground truth agree), the fine level at every ground-truth cell
  (``oracle_gt_cells``: perfect coarse matching), and only the mutual-NN matches at theta = 0 that lie in the
  exact cell or within one cell (``oracle_exact``, ``oracle_within1``: the outliers removed, the fine level kept).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def run() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", type=Path)
    p.add_argument("--scene", type=Path, required=True)
    p.add_argument("--views", type=int, default=10)
    p.add_argument("--threshold", type=float, default=None, help="theta_c (default: the model's)")
    p.add_argument("--pnp-net-px", default="4,6,8,12", help="PnP thresholds to try, network pixels")
    p.add_argument("--topk", default="", help="also PnP on each point's best cell, top K by confidence (e.g. 300,1000)")
    p.add_argument("--readout", choices=("mean", "peak"), default=None,
                   help="fine read-out (default: the model's fine_readout): the heatmap's expectation, or the "
                        "expectation over the 3 x 3 around its peak")
    p.add_argument("--temperature", type=float, default=None,
                   help="the coarse similarity's temperature (default: the model's; another one is inference-only)")
    p.add_argument("--json", type=Path)
    a = p.parse_args()

    import torch

    from stages.data.gt import gt_matches
    from stages.data.scenes import load_scene_data
    from stages.evaluate import pose_errors
    from stages.nets.matching import mutual_nearest
    from stages.nets.model import prepare_scene
    from stages.nets.weights import load_model
    from stages.pnp import PnPConfig, solve
    from stages.images import read_rgb
    from stages.match import _to_tensor
    from stages.training.data import load_train_scene, view_depth

    net, _ = load_model(a.model, "cpu")
    net.eval()
    if net.fine is not None and a.readout:
        net.fine.readout = a.readout
    if a.temperature is not None:
        net.coarse.temperature = a.temperature
    cfg = net.cfg
    th_model = cfg.threshold if a.threshold is None else a.threshold
    W, H = cfg.image_width, cfg.image_height
    wc = W // 8
    s = load_train_scene(load_scene_data(a.scene), cfg.min_opacity)
    if s.full is None:  # depth of the test views is rendered from the full 3DGS
        from stages.gaussians import load_gaussians

        s.full = load_gaussians(s.data.ply)
    sc = prepare_scene(s.gaussians, cfg, seed=0)
    cache = Path(tempfile.mkdtemp(prefix="diag_"))
    net_px = [float(x) for x in a.pnp_net_px.split(",")]
    a.topk = [int(x) for x in a.topk.split(",") if x]
    rows, pnp = [], {x: [] for x in net_px}
    with torch.no_grad():
        Q, F, anchor = net.encode_scene(sc)
        q_np = Q.numpy()
        views = s.data.test
        idx = np.unique(np.linspace(0, len(views) - 1, min(a.views, len(views))).astype(int))
        for vi in idx:
            v = views[vi]
            gt = gt_matches(q_np, v.cam_from_world, v.camera, (W, H), view_depth(cache, s, v), 0.05,
                            sc.pyramid.voxels[-1])
            x = _to_tensor(read_rgb(v.image_path), W, H, "cpu")  # as match prepares a query
            aimg, pts, fine, wcc = net.align(x, Q, F, torch.as_tensor(sc.centre_3), sc.extent)
            conf = net.coarse.confidence(aimg, pts)
            # visible points and the cells they fall in: several points per cell compete for it in the MNN
            r = {"view": v.name, "num_gt": int(len(gt.j_ids)), "gt_cells": int(len(np.unique(gt.i_ids)))}
            # fine level at ground-truth cells
            bi = torch.zeros(len(gt.i_ids), dtype=torch.long)
            gi, gj = torch.as_tensor(gt.i_ids), torch.as_tensor(gt.j_ids)
            gxy, var = net.locate(fine, pts[bi, gj], bi, gi, wcc, None if anchor is None else anchor[gj])
            gxy = gxy.numpy()
            centre = np.stack([gt.i_ids % wc, gt.i_ids // wc], 1) * 8 + 4
            r["fine_err_px"] = float(np.median(np.linalg.norm(gxy - gt.xy, axis=1)))
            r["centre_err_px"] = float(np.median(np.linalg.norm(centre - gt.xy, axis=1)))
            r["fine_var_px2"] = float(np.median(var.numpy().reshape(len(gt.i_ids), -1).mean(1)))
            true_cell = np.full(len(q_np), -1)
            true_cell[gt.j_ids] = gt.i_ids
            true_xy = np.full((len(q_np), 2), np.nan)  # each point's true position (nan: not visible)
            true_xy[gt.j_ids] = gt.xy
            # cells between each match's cell and its point's true one (99: the point is not visible)
            cells_off = lambda i, j: np.where(true_cell[j] >= 0, np.maximum(  # noqa: E731
                abs(i % wc - true_cell[j] % wc), abs(i // wc - true_cell[j] // wc)), 99)
            # coarse level: the cosine similarity of each visible point to its exact cell, to the best of its 8
            # neighbours and to the best cell further away (the logits are these / temperature)
            cos = (net.coarse.similarity(aimg, pts)[0] * net.coarse.temperature).numpy()  # (cells, points)
            ce = cos[gt.i_ids, gt.j_ids]
            near = cells_off(np.arange(cos.shape[0])[None, :], gt.j_ids[:, None]) <= 1  # (pairs, cells): the 3 x 3
            col = cos[:, gt.j_ids].T  # (pairs, cells)
            nb = np.where(near, col, -np.inf)
            nb[np.arange(len(ce)), gt.i_ids] = -np.inf
            far = np.where(near, -np.inf, col)
            top = col.argmax(1)
            r["cos"] = {"exact": float(np.median(ce)), "best_neighbour": float(np.median(nb.max(1))),
                        "best_far": float(np.median(far.max(1))), "exact_is_top": float(np.mean(top == gt.i_ids)),
                        "top_is_neighbour": float(np.mean(near[np.arange(len(ce)), top] & (top != gt.i_ids))),
                        "exact_above_0.9": float(np.mean(ce > 0.9))}
            located = {}  # threshold -> (b, i, j, xy): the matches and where the fine level puts them, once each
            for th in {0.0, th_model}:
                b, i, j = mutual_nearest(conf, th)
                located[th] = (b, i, j, net.locate(fine, pts[b, j], b, i, wcc, None if anchor is None else anchor[j])[0])
            for name, th in (("th0", 0.0), ("model", th_model)):
                b, i, j, mxy = located[th]
                i, j = i.numpy(), j.numpy()
                dist = cells_off(i, j)
                c = conf[0, i, j].numpy()
                # where the fine level puts each match, against the point's true position (what PnP sees)
                err = np.linalg.norm(mxy.numpy() - true_xy[j], axis=1)  # nan for points not visible
                med_at = lambda m: float(np.median(err[m])) if m.any() else None  # noqa: E731
                r[name] = {"matches": int(len(i)), "exact": float(np.mean(dist == 0)) if len(i) else 0.0,
                           "within1": float(np.mean(dist <= 1)) if len(i) else 0.0,
                           "not_visible": float(np.mean(dist == 99)) if len(i) else 0.0,
                           "within2px": float(np.mean(err <= 2)) if len(i) else 0.0,
                           "within4px": float(np.mean(err <= 4)) if len(i) else 0.0,
                           "err_exact_px": med_at(dist == 0), "err_off1_px": med_at(dist == 1),
                           "conf_exact": float(np.median(c[dist == 0])) if (dist == 0).any() else None,
                           "conf_wrong": float(np.median(c[dist > 1])) if (dist > 1).any() else None}
            # PnP at the model's threshold
            b, i, j, xy = located[th_model]
            sx, sy = v.camera.width / W, v.camera.height / H
            kp = xy.numpy() * [sx, sy]
            for px in net_px:
                res = solve(kp, q_np[j.numpy()], v.camera, PnPConfig(max_error=px * max(sx, sy)))
                pnp[px].append(pose_errors(res.cam_from_world, v.cam_from_world) if res.success else (np.inf, np.inf))
            # each visible-candidate point's best cell, the top K by confidence (instead of mutual NN)
            for k in a.topk:
                best = conf[0].max(0)  # over cells, per point
                jj = torch.argsort(best.values, descending=True)[:k]
                ii = best.indices[jj]
                bb = torch.zeros_like(jj)
                xy, _ = net.locate(fine, pts[bb, jj], bb, ii, wcc, None if anchor is None else anchor[jj])
                for px in net_px:
                    res = solve(xy.numpy() * [sx, sy], q_np[jj.numpy()], v.camera, PnPConfig(max_error=px * max(sx, sy)))
                    pnp.setdefault(f"top{k}@{px:g}", []).append(
                        pose_errors(res.cam_from_world, v.cam_from_world) if res.success else (np.inf, np.inf))
            # oracle PnP: which of the 3D points, the fine level or the outliers bounds the pose
            _, i0, j0, xy0 = located[0.0]
            i0, j0 = i0.numpy(), j0.numpy()
            d0 = cells_off(i0, j0)
            oracle = {"oracle_gt": (gt.xy, gt.j_ids), "oracle_gt_cells": (gxy, gt.j_ids),
                      "oracle_exact": (xy0.numpy()[d0 == 0], j0[d0 == 0]),
                      "oracle_within1": (xy0.numpy()[d0 <= 1], j0[d0 <= 1])}
            for name, (kxy, kj) in oracle.items():
                res = solve(np.asarray(kxy) * [sx, sy], q_np[kj], v.camera, PnPConfig(max_error=8 * max(sx, sy)))
                pnp.setdefault(name, []).append(
                    pose_errors(res.cam_from_world, v.cam_from_world) if res.success else (np.inf, np.inf))
            r["oracle_counts"] = {k: int(len(kj)) for k, (_, kj) in oracle.items()}
            rows.append(r)
            print(f"{v.name}: gt {r['num_gt']} in {r['gt_cells']} cells, fine {r['fine_err_px']:.2f} px (centre {r['centre_err_px']:.2f}), "
                  f"var {r['fine_var_px2']:.1f}; MNN@0 {r['th0']['matches']} ({100 * r['th0']['exact']:.0f}% exact, "
                  f"{100 * r['th0']['within1']:.0f}% <=1), MNN@{th_model:g} {r['model']['matches']} "
                  f"({100 * r['model']['exact']:.0f}% exact, {100 * r['model']['within1']:.0f}% <=1)", flush=True)
    med = lambda k: float(np.median([r[k] for r in rows]))  # noqa: E731
    summary = {"model": str(a.model), "scene": str(a.scene), "threshold": th_model, "views": len(rows),
               "fine_err_px": med("fine_err_px"), "centre_err_px": med("centre_err_px"),
               "fine_var_px2": med("fine_var_px2"), "num_gt": med("num_gt"), "gt_cells": med("gt_cells")}
    for name in ("th0", "model"):
        summary[name] = {k: float(np.mean([r[name][k] for r in rows]))
                         for k in ("matches", "exact", "within1", "not_visible", "within2px", "within4px")}
        for k in ("conf_exact", "conf_wrong", "err_exact_px", "err_off1_px"):
            vals = [r[name][k] for r in rows if r[name][k] is not None]
            summary[name][k] = float(np.median(vals)) if vals else None
    summary["cos"] = {k: float(np.median([r["cos"][k] for r in rows])) for k in rows[0]["cos"]}
    summary["pnp"] = {}
    for px, e in pnp.items():
        t = np.array([x[0] for x in e]) * 100
        d = np.array([x[1] for x in e])
        summary["pnp"][px if isinstance(px, str) else f"{px:g}px"] = {"median_cm": float(np.median(t)), "median_deg": float(np.median(d)),
                                       "recall_5cm_5deg": float(np.mean((t < 5) & (d < 5)))}
    print(json.dumps(summary, indent=1))
    if a.json:
        a.json.write_text(json.dumps({"summary": summary, "views": rows}, indent=1) + "\n")


if __name__ == "__main__":
    run()
