#!/usr/bin/env python3
"""The training-free render map beside trained networks, and both pooled, on every query set of a scene.

    python3 scripts/compare_maps.py --scene room1 --out runs/room1_maps --checkpoint runs/room1/snapshots/step000450.safetensors

Each query set the folder holds (stages.protocols.query_sets: another path, the same path, a capture's photos) is
localized by ``gsvisloc localize --map render`` (the scene folder's cameras plus sampled views; OUT/render/<set>/)
and by ``gsvisloc localize -m CKPT`` for each ``--checkpoint`` (OUT/<checkpoint stem>/<set>/); cached, a rerun redoes
nothing. "both" pools their poses per query: of the two refined poses, the one its render verified (an accepted
refinement iteration) with more SIFT inliers, else the verified one, else the render map's; its "first PnP" column
is the first PnP of the method whose refined pose was taken. Times: the map's build (its ``seconds`` attribute)
and the wall time per query of the localize call that made the outputs, map build left out (OUT/.../timing.json;
none for outputs made before it). Writes OUT/compare_maps.{md,json}.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def _cell(m: dict | None) -> str:
    if m is None:
        return "-"
    unit = "%" if m["unit"].startswith("%") else " cm"
    return f"{m['median_t']:.2f}{unit}/{m['median_r_deg']:.2f}°, {100 * m['recall']:.0f}% ({100 * m['recall_tight']:.0f}%)"


def _pooled(a: dict, b: dict) -> dict[str, str]:
    """{query: 'a' or 'b'}: whose refined pose "both" takes (module docstring); b is the render map."""
    from stages.localize import verified

    pick = {}
    for n in sorted(set(a) | set(b)):
        ra, rb = a.get(n), b.get(n)
        va, vb = ra is not None and verified(ra), rb is not None and verified(rb)
        if va and vb:
            pick[n] = "a" if ra["num_inliers"] > rb["num_inliers"] else "b"
        else:
            pick[n] = "a" if va and not vb else "b"
    return pick


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", type=Path, required=True, help="Scene folder with scene.ply, images/ and query sets.")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--checkpoint", type=Path, action="append", default=[], help="A trained model to compare.")
    p.add_argument("--sets", default="", help="Comma-separated query sets (default: every one the scene has).")
    a = p.parse_args()
    from stages.evaluate import EvalConfig, _json_safe, evaluate, load_gt
    from stages.pnp import read_results
    from stages.protocols import localize, query_sets, set_summary
    from stages.render_map import summary as map_summary

    sets = query_sets(a.scene)
    if a.sets:
        sets = [s for s in sets if s.name in {x.strip() for x in a.sets.split(",")}]
    rows = ["Cells: median translation/rotation, recall at 5 cm/5° (10 cm/10°) on metric scenes, 2.5 %/2.5° (1 %/1°) of "
            "the median depth on a capture. Times: map build; wall seconds per query (map build left out).", "",
            "| set | method | first PnP | guided | refined | far (silent) | map s | s/query |", "|---|---|---|---|---|---|---|---|"]
    out_json = {"scene": str(a.scene), "sets": {}}
    for qs in sets:
        runs = {"render map": (None, a.out / "render" / qs.name)}
        runs.update({c.stem: (c, a.out / c.stem / qs.name) for c in a.checkpoint})
        res, results = {}, {}
        n = sum(1 for ln in qs.queries.read_text().splitlines() if ln.strip() and not ln.startswith("#"))
        for label, (ckpt, out) in runs.items():
            timing = out / "timing.json"  # measured on the run that made the outputs (a cached rerun takes none)
            fresh = not (out / "poses.txt").is_file()
            t0 = time.time()
            m = localize(a.scene, ckpt, out, [], log=lambda s: None, query_set=qs)
            wall = time.time() - t0
            build = map_summary(out / "render_map.h5")["seconds"] if ckpt is None else None
            if fresh:
                timing.write_text(json.dumps({"seconds_map": build, "seconds_per_query": (wall - (build or 0)) / n}))
            results[label] = read_results(out / "refined.h5")
            reasons = {k: r["reason"] for k, r in results[label].items()}
            res[label] = {k: set_summary(v, qs.depth, reasons if k == "refined" else None) for k, v in m.items()}
            res[label].update(json.loads(timing.read_text()) if timing.is_file() else
                              {"seconds_map": build, "seconds_per_query": None})
        gt = load_gt(qs.gt)
        names = sorted(gt)
        first = {label: read_results(out / "poses.h5") for label, (_, out) in runs.items()}
        for c in a.checkpoint:
            pick = _pooled(results[c.stem], results["render map"])
            est_ref, est_pnp, reasons = {}, {}, {}
            for q in names:
                label = c.stem if pick.get(q) == "a" else "render map"
                r, r0 = results[label].get(q), first[label].get(q)
                est_ref[q] = r["cam_from_world"] if r and r["success"] else None
                est_pnp[q] = r0["cam_from_world"] if r0 and r0["success"] else None
                reasons[q] = r["reason"] if r else ""
            res[f"both ({c.stem})"] = {
                "pnp": set_summary(evaluate(est_pnp, gt, names, EvalConfig()), qs.depth),
                "refined": set_summary(evaluate(est_ref, gt, names, EvalConfig()), qs.depth, reasons),
                "from_render_map": sum(v == "b" for v in pick.values())}
        for label, r in res.items():
            ref = r.get("refined")
            far = f"{ref['far']} ({ref['far_silent']})" if ref else "-"
            ms = f"{r['seconds_map']:.0f}" if r.get("seconds_map") else "-"
            sq = f"{r['seconds_per_query']:.2f}" if r.get("seconds_per_query") is not None else "-"
            rows.append(f"| {qs.name} ({n}) | {label} | {_cell(r.get('pnp'))} | {_cell(r.get('guided'))} | "
                        f"{_cell(ref)} | {far} | {ms} | {sq} |")
            print(rows[-1], flush=True)
        out_json["sets"][qs.name] = res
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "compare_maps.md").write_text("\n".join(rows) + "\n")
    (a.out / "compare_maps.json").write_text(json.dumps(_json_safe(out_json), indent=2) + "\n")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
