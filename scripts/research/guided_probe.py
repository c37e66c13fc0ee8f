#!/usr/bin/env python3
"""Does matching again around the PnP pose (guided matching) make the network's poses more accurate?

    python3 scripts/research/guided_probe.py RUN/last.safetensors --scene room111 [--json out.json]

A measurement, no training. For every test view of the scene: the network's matches (mutual nearest neighbours
at the model's theta_c), PnP at the auto threshold and the visibility re-solves (as ``localize`` does before
refinement) give a pose P0. Then, from P0, each scene point the 3DGS shows at P0 is projected into the network
image, and its match is the best cell (by dual-softmax confidence, or by raw similarity) among the cells within
``r`` cells of that projection; the fine level places it in that cell's window, and PnP is solved again on
these matches (``--passes`` times, each from the latest pose). The pixels of the image are still matched by
the network only: nothing is rendered but depth (no GS-CPR). With the ground-truth pose as the prior
(``gt_prior``) the same gives the bound of perfect priors.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def best_near(cell_J, j_J, score_LS, wc: int, hc: int, r: int):
    """(i, j): for each point j, the best cell by ``score_LS`` within r cells of ``cell_J`` (its projected cell,
    from :func:`stages.match.guided_pairs`; r = 0 keeps that cell)."""
    import torch

    if r == 0:
        return cell_J, j_J
    cell, j = cell_J.numpy(), j_J.numpy()
    cx, cy = cell % wc, cell // wc
    d = np.arange(-r, r + 1)
    dy, dx = np.meshgrid(d, d, indexing="ij")
    nx, ny = cx[:, None] + dx.reshape(1, -1), cy[:, None] + dy.reshape(1, -1)
    ok = (nx >= 0) & (nx < wc) & (ny >= 0) & (ny < hc)
    cells = np.where(ok, ny * wc + nx, 0)
    sc = np.where(ok, score_LS[torch.as_tensor(cells), torch.as_tensor(j)[:, None]].numpy(), -np.inf)
    return torch.as_tensor(cells[np.arange(len(j)), sc.argmax(1)]), j_J


def run() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", type=Path)
    p.add_argument("--scene", type=Path, required=True)
    p.add_argument("--views", type=int, default=0, help="at most this many test views (0: all)")
    p.add_argument("--radii", default="0,1,2")
    p.add_argument("--passes", type=int, default=2)
    p.add_argument("--json", type=Path)
    a = p.parse_args()

    import torch

    from stages.data.scenes import load_scene_data
    from stages.evaluate import pose_errors
    from stages.gaussians import load_gaussians
    from stages.images import read_rgb
    from stages.match import _to_tensor, guided_pairs
    from stages.nets.matching import mutual_nearest
    from stages.nets.model import prepare_scene
    from stages.nets.weights import load_model
    from stages.pnp import VISIBILITY_TOL, PnPConfig, auto_max_error, solve, solve_visible, visible_points
    from stages.training.data import load_train_scene

    torch.set_num_threads(1)
    net, _ = load_model(a.model, "cpu")
    net.eval()
    cfg = net.cfg
    W, H = cfg.image_width, cfg.image_height
    wc, hc = W // 8, H // 8
    s = load_train_scene(load_scene_data(a.scene), cfg.min_opacity)
    full = s.full if s.full is not None else load_gaussians(s.data.ply)
    sc = prepare_scene(s.gaussians, cfg, seed=0)
    radii = [int(x) for x in a.radii.split(",")]
    res: dict[str, list] = {}
    add = lambda k, M, v: res.setdefault(k, []).append(  # noqa: E731
        pose_errors(M, v.cam_from_world) if M is not None else (np.inf, np.inf))
    with torch.no_grad():
        Q, F, anchor = net.encode_scene(sc)
        X = Q.numpy().astype(np.float64)
        views = s.data.test
        if a.views:
            views = [views[k] for k in np.unique(np.linspace(0, len(views) - 1, a.views).astype(int))]
        for v in views:
            x = _to_tensor(read_rgb(v.image_path), W, H, "cpu")
            aimg, pts, fine, wcc = net.align(x, Q, F, torch.as_tensor(sc.centre_3), sc.extent)
            conf = net.coarse.confidence(aimg, pts)
            sim = net.coarse.similarity(aimg, pts)
            sx, sy = v.camera.width / W, v.camera.height / H
            pcfg = PnPConfig(max_error=auto_max_error(cfg, (sx, sy)))
            loc = lambda i, j: net.locate(  # noqa: E731
                fine, pts[torch.zeros_like(j), j], torch.zeros_like(j), i, wcc,
                None if anchor is None else anchor[j])[0].numpy() * [sx, sy]
            b, i, j = mutual_nearest(conf, cfg.threshold)
            kp = loc(i, j)
            r0 = solve_visible(kp, X[j.numpy()], v.camera, pcfg, full)
            P0 = r0.cam_from_world if r0.success else None
            add("pnp", P0, v)
            line = [f"{v.name}: pnp {100 * res['pnp'][-1][0]:.1f} cm"]
            for prior_name, prior in (("pnp", P0), ("gt_prior", v.cam_from_world)):
                for score_name, score in (("conf", conf[0]), ("sim", sim[0])):
                    for r in radii:
                        if r == 0 and score_name != "conf":
                            continue  # one candidate cell: the score does not choose
                        P = prior
                        for k in range(a.passes):
                            key = f"{prior_name}+guided_{score_name if r else 'cell'}_r{r}_pass{k + 1}"
                            if P is not None:
                                seen = visible_points(full, v.camera, P, X, VISIBILITY_TOL, 0)
                                gi, gj = best_near(*guided_pairs(X, v.camera, P, seen, (W, H)), score, wc, hc, r)
                                rr = solve(loc(gi, gj), X[gj.numpy()], v.camera, pcfg) if len(gj) >= 4 else None
                                P = rr.cam_from_world if rr is not None and rr.success else None
                            add(key, P, v)
                        if prior_name == "pnp" and score_name == "conf":
                            line.append(f"r{r} {100 * res[key][-1][0]:.1f}")
            print(" ".join(line), flush=True)
    summary = {}
    for k, e in res.items():
        t, d = np.array([x[0] for x in e]) * 100, np.array([x[1] for x in e])
        summary[k] = {"median_cm": float(np.median(t)), "median_deg": float(np.median(d)),
                      "recall_5cm_5deg": float(np.mean((t < 5) & (d < 5))), "views": len(e)}
        print(f"{k:40s} {summary[k]['median_cm']:7.2f} cm {summary[k]['median_deg']:6.2f} deg "
              f"{100 * summary[k]['recall_5cm_5deg']:5.1f} %")
    if a.json:
        a.json.write_text(json.dumps({"model": str(a.model), "scene": str(a.scene), "summary": summary}, indent=1) + "\n")


if __name__ == "__main__":
    run()
