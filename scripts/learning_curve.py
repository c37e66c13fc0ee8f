#!/usr/bin/env python3
"""Accuracy against training minutes, on every query set of the scene: localize them with each snapshot of a run.

    gsvisloc train --scenes room1 -o runs/room1 --minutes 30 --snapshot-minutes 5
    python3 scripts/learning_curve.py runs/room1 --scene room1 --out runs/room1_curve

The query sets are those the scene folder holds (stages.protocols.query_sets): views on another path
(``queries_other_path.txt`` + ``gt_other_path.txt``, written by ``scripts/user_scene.py`` from ``synth
--test-views N``), the held-out views of the training path (``queries_with_intrinsics.txt`` + ``gt_test.txt``) and a
real capture's query photos (``gt_query.txt``, scored in % of the capture's median depth from its ``info.json``).
Each snapshot (RUN/snapshots/step*.safetensors, and RUN/last.safetensors) goes through ``gsvisloc localize`` (with
``--localize-args``, default none: the user's defaults) into OUT/step<N>/<set>/ (cached: a rerun redoes nothing).
The table gives, per snapshot and set, the median translation/rotation error and the recall of the first PnP, the
guided PnP (unless --no-guided) and after refinement, and how many views refinement leaves far off (and of those,
how many came without a reason: not localized, or unverified). Writes
OUT/learning_curve.{md,json}.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import _protocol_args as A


def _checkpoints(run: Path, extra: list[Path]) -> list[tuple[float, int, Path]]:
    paths = sorted((run / "snapshots").glob("step*.safetensors")) + [run / "last.safetensors"] + extra
    seen, out = set(), []
    for p in paths:
        meta = p.with_suffix(".json")
        if not p.is_file() or not meta.is_file():
            continue
        t = json.loads(meta.read_text()).get("train", {})
        step = int(t.get("global_step", -1))
        if step in seen:
            continue
        seen.add(step)
        out.append((float(t.get("train_seconds", float("nan"))) / 60.0, step, p))
    return sorted(out, key=lambda x: x[1])


def _cell(m: dict | None) -> tuple[str, str]:
    if m is None:
        return "-", "-"
    unit = "%" if m["unit"].startswith("%") else " cm"
    return f"{m['median_t']:.2f}{unit}/{m['median_r_deg']:.2f}°", f"{100 * m['recall']:.0f}% ({100 * m['recall_tight']:.0f}%)"


def run():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path, help="Training run folder.")
    p.add_argument("--scene", type=Path, required=True, help="Scene folder with scene.ply, images/ and query sets.")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--sets", default="", help="Comma-separated query sets to score (default: every one the scene has).")
    p.add_argument("--checkpoint", type=Path, action="append", default=[], help="Further checkpoints to include.")
    p.add_argument("--localize-args", default="", help="Extra 'gsvisloc localize' flags (default: none).")
    a = p.parse_args()
    from stages.evaluate import _json_safe
    from stages.pnp import read_results
    from stages.protocols import localize, query_sets, set_summary

    sets = query_sets(a.scene)
    if a.sets:
        want = [s.strip() for s in a.sets.split(",") if s.strip()]
        unknown = sorted(set(want) - {s.name for s in sets})
        if unknown:
            raise SystemExit(f"{a.scene}: no query set {', '.join(unknown)} (it has {', '.join(s.name for s in sets)})")
        sets = [s for s in sets if s.name in want]
    ckpts = _checkpoints(a.run, a.checkpoint)
    if not ckpts:
        raise SystemExit(f"{a.run}: no snapshots or last.safetensors")
    rows = ["Recall: 5 cm/5° (10 cm/10°) on metric scenes, 2.5 %/2.5° (1 %/1°) of the median depth on a capture; "
            "far: refined views off by more than 1 m (20 % of depth), in brackets those with no reason given.", "",
            "| minutes | step | set | PnP | PnP recall | guided | guided recall | refined | refined recall | far |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    table = []
    for minutes, step, ckpt in ckpts:
        point = {"minutes": minutes, "step": step, "checkpoint": str(ckpt), "sets": {}}
        for qs in sets:
            res = localize(a.scene, ckpt, a.out / f"step{step:06d}" / qs.name, A.split(a.localize_args),
                           log=lambda s: None, query_set=qs)
            out = a.out / f"step{step:06d}" / qs.name
            reasons = {n: r["reason"] for n, r in read_results(out / "refined.h5").items()} \
                if (out / "refined.h5").is_file() else None
            summ = {k: set_summary(m, qs.depth, reasons if k == "refined" else None) for k, m in res.items()}
            point["sets"][qs.name] = summ
            (pm, pr), (gm, gr), (rm, rr) = (_cell(summ.get(k)) for k in ("pnp", "guided", "refined"))
            far = f"{summ['refined']['far']} ({summ['refined']['far_silent']})" if "refined" in summ else "-"
            rows.append(f"| {minutes:.0f} | {step} | {qs.name} | {pm} | {pr} | {gm} | {gr} | {rm} | {rr} | {far} |")
            print(rows[-1], flush=True)
        table.append(point)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "learning_curve.md").write_text("\n".join(rows) + "\n")
    (a.out / "learning_curve.json").write_text(json.dumps(_json_safe({"points": table}), indent=2) + "\n")
    print("\n".join(rows))


if __name__ == "__main__":
    A.main(run)
