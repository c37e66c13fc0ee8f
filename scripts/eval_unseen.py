#!/usr/bin/env python3
"""Accuracy of a model on scenes it never saw: localize every scene's test queries, before and after refine.

    bash scripts/cross_scenes.sh runs/cross                     # the scene set (unseen/ is never trained on)
    python3 scripts/eval_unseen.py runs/cross/unseen/* --out runs/eval_unseen            # the shipped model
    python3 scripts/eval_unseen.py runs/cross/unseen/* --out runs/eval_x --model runs/x/last.safetensors

Each scene (a synth output or any folder with scene.ply, images/, queries_with_intrinsics.txt, gt_test.txt)
goes through `gsvisloc localize` (PnP, then GS-CPR refinement) into OUT/<scene>/ (cached: a rerun redoes
nothing). Prints the per-scene table with the average over scenes (the papers' convention) and the figures
pooled over every query; writes OUT/eval_unseen.{md,json}.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import _protocol_args as A


def pooled(results: dict) -> dict:
    """Median errors and recalls over every query of every scene, per stage (pnp / refined)."""
    out = {}
    for key in ("pnp", "refined"):
        qs = [q for r in results.values() if key in r for q in r[key]["per_query"].values()]
        if not qs:
            continue
        t, r = np.array([q["t_cm"] for q in qs]), np.array([q["r_deg"] for q in qs])
        out[key] = {"num_queries": len(qs), "median_t_cm": float(np.median(t)), "median_r_deg": float(np.median(r)),
                    "recall": {f"{tc}cm_{rd}deg": float(np.mean((t < tc) & (r < rd)))
                               for tc, rd in ((1, 1), (5, 5), (10, 10), (50, 5))}}
    return out


def run():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenes", type=Path, nargs="+", help="Scene folders.")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--model", type=Path, default=None, help="Model checkpoint (default: the shipped model).")
    p.add_argument("--localize-args", default="", help="Extra 'gsvisloc localize' flags, e.g. '--threshold 0'.")
    a = p.parse_args()
    from gsvisloc_cli.weights import resolve_model
    from stages.evaluate import _json_safe
    from stages.protocols import check_scene, localize, table

    model = resolve_model(a.model)
    for s in a.scenes:
        check_scene(s)
    results = {}
    for s in a.scenes:
        results[s.name] = localize(s, model, a.out / s.name, A.split(a.localize_args), log=lambda m: None)
        r = results[s.name]
        print(f"{s.name}: " + ", ".join(f"{k} {v['median_t_cm']:.1f} cm/{v['median_r_deg']:.2f}° "
                                        f"{100 * v['recall']['5cm_5deg']:.0f}% <5cm,5°" for k, v in r.items()), flush=True)
    md, summary = table(results, f"model {model.name}")
    pool = pooled(results)
    lines = [md, "| pooled over queries | n | median cm/° | 1 cm/1° | 5 cm/5° | 10 cm/10° | 50 cm/5° |",
             "|---|---|---|---|---|---|---|"]
    for k, v in pool.items():
        rc = v["recall"]
        lines.append(f"| {k} | {v['num_queries']} | {v['median_t_cm']:.2f}/{v['median_r_deg']:.3f} | "
                     + " | ".join(f"{100 * rc[x]:.1f}%" for x in ("1cm_1deg", "5cm_5deg", "10cm_10deg", "50cm_5deg"))
                     + " |")
    text = "\n".join(lines) + "\n"
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "eval_unseen.md").write_text(text)
    (a.out / "eval_unseen.json").write_text(json.dumps(_json_safe(
        {"model": str(model), "localize_args": a.localize_args, "per_scene": summary, "pooled": pool}), indent=2) + "\n")
    print(text)


if __name__ == "__main__":
    A.main(run)
