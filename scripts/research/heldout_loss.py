#!/usr/bin/env python3
"""How well a model matches on scenes it did not train on, before any pose: its coarse loss on their test views.

    python3 scripts/research/heldout_loss.py MODEL.safetensors --scenes S1 S2 ... [--views 10] [--json out.json]

For each scene (a synth output or any scene folder with test views and depth, or depth rendered from its 3DGS),
the scene encoded as in inference (its first subsample, seed 0), each of up to --views evenly spaced test views
as `match` prepares a query, and the ground truth as training builds it (stages/data/gt.py); in eval mode:
- the coarse loss the training minimizes (the neighbour-tolerant cross-entropy of the default recipe), beside
  chance, log(cells) + log(points): the loss of a network that scores every pair alike. A model that memorized
  its training scenes sits near chance here (issue 14: 12.5 on unseen against 7.9 on training scenes);
- the share of visible points whose most confident cell is their own (top-1) and within one cell (top-1 +- 1).
Pooled over views: the mean loss and the shares over all ground-truth points. A number that could only
go down by learning to match, and that moves long before any pose comes within 5 cm.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def scene_loss(net, scene_dir: Path, views: int, cache: Path) -> dict:
    import torch

    from stages.data.gt import gt_matches
    from stages.data.scenes import load_scene_data
    from stages.gaussians import load_gaussians
    from stages.images import read_rgb
    from stages.match import _to_tensor
    from stages.nets.losses import soft_coarse_loss
    from stages.nets.model import prepare_scene
    from stages.training.config import TrainConfig
    from stages.training.data import load_train_scene, view_depth

    cfg, tc = net.cfg, TrainConfig()
    W, H = cfg.image_width, cfg.image_height
    wc = W // 8
    s = load_train_scene(load_scene_data(scene_dir), cfg.min_opacity)
    if s.full is None:  # test views' depth is rendered from the full 3DGS
        s.full = load_gaussians(s.data.ply)
    test = s.data.test
    if not test:
        raise SystemExit(f"{scene_dir}: no test views")
    sc = prepare_scene(s.gaussians, cfg, seed=0)
    losses, n_gt, top1, near1 = [], 0, 0, 0
    with torch.no_grad():
        Q, F, _ = net.encode_scene(sc)
        q_np = Q.numpy()
        for vi in np.unique(np.linspace(0, len(test) - 1, min(views, len(test))).astype(int)):
            v = test[vi]
            gt = gt_matches(q_np, v.cam_from_world, v.camera, (W, H), view_depth(cache, s, v), tc.rel_tol,
                            tc.abs_tol_voxels * sc.pyramid.voxels[-1])
            if len(gt.j_ids) == 0:
                continue
            img, pts, _, _ = net.align(_to_tensor(read_rgb(v.image_path), W, H, "cpu"), Q, F,
                                       torch.as_tensor(sc.centre_3), sc.extent)
            lc = net.coarse.log_confidence(img, pts)
            lc = lc[0] if isinstance(lc, tuple) else lc  # dustbin models: log S only
            z = torch.zeros(len(gt.j_ids), dtype=torch.long)
            loss = soft_coarse_loss(lc, z, torch.as_tensor(gt.i_ids).long(), torch.as_tensor(gt.j_ids).long(),
                                    torch.as_tensor(gt.xy).float(), (wc, H // 8), tc.soft_sigma)
            losses.append(float(loss))
            best = lc[0].argmax(0).numpy()[gt.j_ids]  # each visible point's most confident cell
            d = np.maximum(abs(best % wc - gt.i_ids % wc), abs(best // wc - gt.i_ids // wc))
            n_gt += len(d)
            top1 += int((d == 0).sum())
            near1 += int((d <= 1).sum())
    chance = math.log(wc * (H // 8)) + math.log(len(q_np))
    return {"scene": scene_dir.name, "views": len(losses), "num_gt": n_gt, "coarse_loss": float(np.mean(losses)),
            "chance": chance, "top1": top1 / max(n_gt, 1), "top1_within1": near1 / max(n_gt, 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", type=Path)
    p.add_argument("--scenes", type=Path, nargs="+", required=True)
    p.add_argument("--views", type=int, default=10, help="test views per scene, evenly spaced")
    p.add_argument("--json", type=Path)
    a = p.parse_args()

    import torch

    from stages.nets.weights import load_model

    torch.set_num_threads(min(2, torch.get_num_threads()))
    net, _ = load_model(a.model, "cpu")
    net.eval()
    rows = []
    with tempfile.TemporaryDirectory(prefix="heldout_") as cache:
        for d in a.scenes:
            r = scene_loss(net, d, a.views, Path(cache))
            rows.append(r)
            print(f"{r['scene']}: coarse loss {r['coarse_loss']:.2f} (chance {r['chance']:.2f}), top-1 "
                  f"{100 * r['top1']:.1f} %, within one cell {100 * r['top1_within1']:.1f} % "
                  f"({r['num_gt']} points, {r['views']} views)", flush=True)
    n = sum(r["num_gt"] for r in rows)
    pooled = {"coarse_loss": float(np.mean([r["coarse_loss"] for r in rows])),
              "chance": float(np.mean([r["chance"] for r in rows])),
              "top1": sum(r["top1"] * r["num_gt"] for r in rows) / max(n, 1),
              "top1_within1": sum(r["top1_within1"] * r["num_gt"] for r in rows) / max(n, 1)}
    print(f"mean over scenes: coarse loss {pooled['coarse_loss']:.2f} (chance {pooled['chance']:.2f}); pooled "
          f"top-1 {100 * pooled['top1']:.1f} %, within one cell {100 * pooled['top1_within1']:.1f} %")
    if a.json:
        a.json.write_text(json.dumps({"model": str(a.model), "scenes": rows, "pooled": pooled}, indent=1))


if __name__ == "__main__":
    main()
