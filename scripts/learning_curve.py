#!/usr/bin/env python3
"""Accuracy against training minutes: localize a scene's test queries with every snapshot of a training run.

    gsvisloc train --scenes room1 -o runs/room1 ... --snapshot-minutes 10
    python3 scripts/learning_curve.py runs/room1 --scene room1 --out runs/room1_curve

Each snapshot (RUN/snapshots/step*.safetensors, and RUN/last.safetensors) goes through `gsvisloc localize`
(PnP, then GS-CPR refinement) into OUT/step<N>/ (cached: a rerun redoes nothing); the table gives training
minutes, median cm/° and recall at 5 cm/5° of the first PnP, of the guided PnP (unless --localize-args
has --no-guided) and after refinement. Writes OUT/learning_curve.{md,json}.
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


def run():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path, help="Training run folder.")
    p.add_argument("--scene", type=Path, required=True, help="Scene folder with scene.ply, images/, "
                                                             "queries_with_intrinsics.txt, gt_test.txt.")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--checkpoint", type=Path, action="append", default=[], help="Further checkpoints to include.")
    p.add_argument("--localize-args", default="--threshold 0", help="Extra 'gsvisloc localize' flags "
                                                                    "(default: every mutual nearest neighbour).")
    a = p.parse_args()
    from stages.protocols import check_scene, localize

    check_scene(a.scene)
    ckpts = _checkpoints(a.run, a.checkpoint)
    if not ckpts:
        raise SystemExit(f"{a.run}: no snapshots or last.safetensors")
    rows = ["| training minutes | step | PnP cm/° | PnP recall 5 cm/5° | guided cm/° | guided recall 5 cm/5° "
            "| refined cm/° | refined recall 5 cm/5° |", "|---|---|---|---|---|---|---|---|"]
    table = []
    for minutes, step, ckpt in ckpts:
        res = localize(a.scene, ckpt, a.out / f"step{step:06d}", A.split(a.localize_args), log=lambda s: None)
        cell = {k: (m["median_t_cm"], m["median_r_deg"], m["recall"]["5cm_5deg"]) for k, m in res.items()}
        table.append({"minutes": minutes, "step": step, "checkpoint": str(ckpt),
                      **{k: {"median_t_cm": v[0], "median_r_deg": v[1], "recall_5cm_5deg": v[2]} for k, v in cell.items()}})
        f = lambda k: (f"{cell[k][0]:.1f}/{cell[k][1]:.2f}", f"{100 * cell[k][2]:.0f}%") if k in cell else ("-", "-")  # noqa: E731
        (pm, pr), (gm, gr), (rm, rr) = f("pnp"), f("guided"), f("refined")
        rows.append(f"| {minutes:.0f} | {step} | {pm} | {pr} | {gm} | {gr} | {rm} | {rr} |")
        print(rows[-1], flush=True)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "learning_curve.md").write_text("\n".join(rows) + "\n")
    from stages.evaluate import _json_safe

    (a.out / "learning_curve.json").write_text(json.dumps(_json_safe({"points": table}), indent=2) + "\n")
    print("\n".join(rows))


if __name__ == "__main__":
    A.main(run)
