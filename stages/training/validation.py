"""Validation during training: PnP poses (before refinement) from the network's matches on held-out views."""
from __future__ import annotations

import numpy as np


def validate(model, val_scenes, scene_input, cfg, net_wh: tuple[int, int]) -> dict:
    """Median error and recall at 5 cm / 5 deg (and 10 cm / 5 deg) of ``cfg.val_views`` test views per scene,
    at each of ``cfg.val_thresholds`` (0: every mutual nearest neighbour). ``scene_input(s, si)`` gives a
    scene's fixed validation subsample. PnP uses the query's full camera and the pnp stage's auto threshold
    (stages/pnp.py ``auto_max_error``)."""
    import torch

    from ..evaluate import pose_errors
    from ..images import read_rgb
    from ..match import _to_tensor
    from ..nets.matching import mutual_nearest
    from ..pnp import PnPConfig, auto_max_error, solve

    model.eval()
    W, H = net_wh
    device = next(model.parameters()).device
    errs = {th: [] for th in cfg.val_thresholds}
    with torch.no_grad():
        for si, s in enumerate(val_scenes):
            sc = scene_input(s, si)
            Q, F, anchor = model.encode_scene(sc)
            idx = np.unique(np.linspace(0, len(s.data.test) - 1, min(cfg.val_views, len(s.data.test))).astype(int))
            for vi in idx:
                view = s.data.test[vi]
                x = _to_tensor(read_rgb(view.image_path), W, H, device)  # as match prepares a query
                aimg, pts, fine, wc = model.align(x, Q, F, torch.as_tensor(sc.centre_3, device=device), sc.extent)
                conf = model.coarse.confidence(aimg, pts)
                sx, sy = view.camera.width / W, view.camera.height / H
                max_err = auto_max_error(model.cfg, (sx, sy))
                for th in cfg.val_thresholds:
                    b, i, j = mutual_nearest(conf, th)
                    xy, _ = model.locate(fine, pts[b, j], b, i, wc, None if anchor is None else anchor[j])
                    kp = xy.cpu().numpy() * [sx, sy]
                    r = solve(kp, Q[j].cpu().numpy(), view.camera, PnPConfig(max_error=max_err))
                    errs[th].append(pose_errors(r.cam_from_world, view.cam_from_world) if r.success
                                    else (np.inf, np.inf))
    out = {}
    for th, e in errs.items():
        t = np.array([x[0] for x in e]) * 100
        r = np.array([x[1] for x in e])
        out[f"th{th}"] = {"median_t_cm": float(np.median(t)), "median_r_deg": float(np.median(r)),
                          "recall_5cm_5deg": float(np.mean((t < 5) & (r < 5))),
                          "recall_10cm_5deg": float(np.mean((t < 10) & (r < 5))),
                          "localized": float(np.mean(np.isfinite(t)))}
    out["recall_5cm_5deg"] = max(v["recall_5cm_5deg"] for v in out.values())
    return out
