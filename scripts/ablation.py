#!/usr/bin/env python3
"""The paper's ablation table (Table 5) on any scene set: train every variant, localize the test views, tabulate.

    python3 scripts/ablation.py --scenes SCENE [--scenes SCENE ...] -o OUT [--preset cpu] [--epochs 100]
        [--minutes 60] [--image-size WxH] [--batch-size 1] [--seed 0] [--backbone-weights FILE]
        [--variants full,no_alignment] [--mode single|multi] [--dry-run] [--json]

Variants, each one `gsvisloc train` switch on top of the common flags (every variant from random weights,
`--init-from none`, as the paper trains each from scratch):
  full               the whole model
  no_3d_encoder      --scene-encoder linear      (sampled Gaussians through one linear layer, no KPConv)
  frozen_2d_encoder  --freeze-image-encoder      (ConvFormer backbone not fine-tuned; pass --backbone-weights)
  no_alignment       --no-align                  (dual-softmax straight on the encoder outputs)
  coarse_only        --coarse-only               (no fine-level matching: matches at coarse cell centres)

Every stage is a subprocess of the gsvisloc CLI, printed before it runs, so that each can be rerun by hand:
  OUT/scenes/<scene>/{queries.txt,gt_test.txt}       the scene's test views (hloc lists)
  OUT/<variant>/<model>/                             `gsvisloc train` run folder (+ train.log); <model> is the
                                                     scene in single mode (one model per scene, as the paper),
                                                     "multi" in multi mode (one model for every scene)
  OUT/<variant>/<model>/localize/<scene>/            `gsvisloc localize` artifacts, `gsvisloc evaluate` output
                                                     metrics_pnp.json (and metrics.json when refining)
  OUT/ablation.json, OUT/ablation.md                 the table
The poses are PnP poses before refinement, as in the paper's Table 5 (--refine-iterations N adds GS-CPR and
reports both). --epochs and --minutes are per model; --minutes counts training time over every rerun.

Resumable: a rerun skips what is finished (a model whose run reached --epochs or --minutes, a localization
made with the current checkpoint) and continues the rest (`train --resume`, localize's cached artifacts). A
rerun with other common flags stops at `train --resume`, which refuses a run folder made otherwise.
"""
from __future__ import annotations

import argparse
import json
import math
import shlex
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

VARIANTS = {  # name: (train flags, the paper's row label)
    "full": ([], "full"),
    "no_3d_encoder": (["--scene-encoder", "linear"], "no 3D encoder"),
    "frozen_2d_encoder": (["--freeze-image-encoder"], "no 2D encoder fine-tuning"),
    "no_alignment": (["--no-align"], "no 3D-2D alignment"),
    "coarse_only": (["--coarse-only"], "no fine-level matching"),
}
CLI = [sys.executable, "-m", "gsvisloc_cli"]


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=Path, action="append", required=True,
                    help="scene folder (synth output, COLMAP model + images, or transforms.json); repeat")
    ap.add_argument("-o", "--output", type=Path, required=True, help="output folder (see the layout above)")
    ap.add_argument("--variants", default=",".join(VARIANTS),
                    help=f"comma-separated subset of {', '.join(VARIANTS)} (default: all, in this order)")
    ap.add_argument("--mode", choices=["single", "multi"], default="single",
                    help="single: one model per scene and variant; multi: one model for all scenes per variant")
    ap.add_argument("--preset", default="cpu", help="model preset (cpu or paper)")
    ap.add_argument("--epochs", type=int, default=100, help="epochs per model")
    ap.add_argument("--minutes", type=float, default=None, help="training minutes per model (over every rerun)")
    ap.add_argument("--image-size", default=None,
                    help="training resolution WxH (default: the recipe's, as train takes it)")
    ap.add_argument("--batch-size", type=int, default=1)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backbone-weights", default=None, help="ConvFormer ImageNet checkpoint file (or 'hub')")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--checkpoint", choices=["last", "best"], default="last",
                    help="which checkpoint localizes (best is chosen on the test views, so last is the honest "
                         "default; best falls back to last before the first validation)")
    ap.add_argument("--refine-iterations", type=int, default=0, help="GS-CPR iterations (0: PnP poses only)")
    ap.add_argument("--threshold", type=float, default=None, help="coarse confidence threshold of localize")
    ap.add_argument("--units-per-metre", type=float, default=1.0, help="scene units in one metre")
    ap.add_argument("--dry-run", action="store_true", help="print the commands of every stage; run nothing")
    ap.add_argument("--json", action="store_true", help="print the result as JSON on stdout (table on stderr)")
    a = ap.parse_args(argv)
    a.variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    bad = [v for v in a.variants if v not in VARIANTS]
    if bad or not a.variants:
        ap.error(f"--variants: unknown {', '.join(bad) or '(none given)'}; choose from {', '.join(VARIANTS)}")
    names = [s.name for s in a.scenes]
    if len(set(names)) != len(names):
        ap.error("--scenes: two scene folders share a name; the table and OUT/ are keyed by folder name")
    return a


def say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


# ---------------------------------------------------------------- scenes

def test_views(spec: Path, out: Path, write: bool) -> dict:
    """The scene's test views as hloc lists under OUT/scenes/<scene>/ (whatever layout the scene has)."""
    from stages.data.scenes import load_scene_data
    from stages.geometry import rigid_from_matrix, write_poses, write_queries

    sd = load_scene_data(spec)
    if not sd.test:
        raise SystemExit(f"{spec}: the scene has no test views to localize")
    folders = {str(v.image_path)[: -len(v.name)] for v in sd.test if str(v.image_path).endswith(v.name)}
    if len(folders) != 1 or not all(str(v.image_path).endswith(v.name) for v in sd.test):
        raise SystemExit(f"{spec}: the test images do not share one folder their names are relative to")
    d = out / "scenes" / spec.name
    paths = {"ply": sd.ply, "images": Path(folders.pop()), "queries": d / "queries.txt", "gt": d / "gt_test.txt",
             "num_test": len(sd.test)}
    if write:
        d.mkdir(parents=True, exist_ok=True)
        write_queries(paths["queries"], {v.name: v.camera for v in sd.test})
        write_poses(paths["gt"], {v.name: rigid_from_matrix(v.cam_from_world) for v in sd.test})
    return paths


# ---------------------------------------------------------------- stages

def run(cmd: list[str], log: Path | None, dry: bool) -> subprocess.CompletedProcess | None:
    """One CLI stage: printed (as a command one can paste), run, its output (the stage's JSON summary) kept in
    ``log``."""
    text = shlex.join(cmd)
    if dry:
        print(text, flush=True)
        return None
    say(f"$ {text}")
    r = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "a") as f:
            f.write(f"$ {text}\n{r.stderr}{r.stdout}")
    if r.returncode != 0:
        say(f"  failed (exit {r.returncode}): {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else ''}")
    return r


def train_state(run_dir: Path) -> dict | None:
    """Epoch and cumulative training seconds of the run folder's last checkpoint (None: no checkpoint yet)."""
    meta = run_dir / "last.json"
    if not meta.is_file():
        return None
    t = json.loads(meta.read_text())["train"]
    return {"epoch": int(t["epoch"]), "train_seconds": float(t.get("train_seconds", 0.0))}


def minutes_left(a: argparse.Namespace, state: dict | None) -> float | None:
    """Training minutes still to go (None: no time budget); <= 0 when the budget is spent."""
    if a.minutes is None:
        return None
    spent = state["train_seconds"] if state else 0.0
    left = a.minutes * 60 - spent
    return 0.0 if left <= min(1.0, 0.01 * a.minutes * 60) and state else left / 60  # a step's rounding is spent


def train(a: argparse.Namespace, variant: str, scenes: list[Path], run_dir: Path) -> str:
    """'skipped' (finished before), 'trained' or 'failed'."""
    state = train_state(run_dir)
    left = minutes_left(a, state)
    if state is not None and (state["epoch"] >= a.epochs or (left is not None and left <= 0)):
        return "skipped"
    cmd = [*CLI, "train", *[x for s in scenes for x in ("--scenes", str(s))], "-o", str(run_dir),
           "--preset", a.preset, "--mode", a.mode, "--epochs", str(a.epochs), "--batch-size", str(a.batch_size),
           "--lr", repr(a.lr), "--seed", str(a.seed), "--device", a.device, "--init-from", "none",
           *VARIANTS[variant][0]]
    if a.image_size:
        cmd += ["--image-size", a.image_size]
    if a.backbone_weights:
        cmd += ["--backbone-weights", a.backbone_weights]
    if left is not None:
        cmd += ["--minutes", f"{max(left, 1e-6):.6g}"]
    if state is not None:
        cmd += ["--resume"]
    cmd += ["--json", "-q"]
    r = run(cmd, run_dir / "train.log", a.dry_run)
    return "trained" if r is None or r.returncode == 0 else "failed"


def checkpoint(a: argparse.Namespace, run_dir: Path) -> Path:
    best = run_dir / "best.safetensors"
    return best if a.checkpoint == "best" and best.is_file() else run_dir / "last.safetensors"


def localize(a: argparse.Namespace, ckpt: Path, scene: dict, loc_dir: Path) -> str:
    """'skipped', 'localized' or 'failed'. A localization made with another checkpoint is started afresh."""
    model_id = None
    if not a.dry_run:
        from stages.artifacts import sha256_file

        model_id = sha256_file(ckpt)
        stamp = loc_dir / "model_id.txt"
        done = stamp.is_file() and stamp.read_text().strip() == model_id
        if done and (loc_dir / "metrics_pnp.json").is_file() and (
                a.refine_iterations == 0 or (loc_dir / "metrics.json").is_file()):
            return "skipped"
        if not done and loc_dir.exists():
            shutil.rmtree(loc_dir)  # made with an older checkpoint of a resumed run
        loc_dir.mkdir(parents=True, exist_ok=True)
        stamp.write_text(model_id + "\n")
    log = loc_dir / "localize.log"
    cmd = [*CLI, "localize", "--scene", str(scene["ply"]), "--queries", str(scene["queries"]), "--images",
           str(scene["images"]), "-m", str(ckpt), "-o", str(loc_dir), "--refine-iterations",
           str(a.refine_iterations), "--device", a.device, "--json", "-q"]
    if a.threshold is not None:
        cmd += ["--threshold", repr(a.threshold)]
    r = run(cmd, log, a.dry_run)
    if r is not None and r.returncode != 0:
        return "failed"
    for poses, metrics in [("poses.h5", "metrics_pnp.json")] + ([("refined.h5", "metrics.json")]
                                                                 if a.refine_iterations > 0 else []):
        r = run([*CLI, "evaluate", str(loc_dir / poses), "--gt", str(scene["gt"]), "--queries", str(scene["queries"]),
                 "-o", str(loc_dir / metrics), "--units-per-metre", repr(a.units_per_metre), "--scene-name",
                 loc_dir.name, "--json", "-q"], log, a.dry_run)
        if r is not None and r.returncode != 0:
            return "failed"
    return "localized"


# ---------------------------------------------------------------- table

def summarise(per_scene: dict[str, dict]) -> dict:
    """Pooled over every test view: median errors and recall; plus the mean of the per-scene medians."""
    t = [float(q["t_cm"]) for m in per_scene.values() for q in m["per_query"].values()]
    r = [float(q["r_deg"]) for m in per_scene.values() for q in m["per_query"].values()]
    n = len(t)
    return {"num_queries": n, "num_localized": int(sum(m["num_localized"] for m in per_scene.values())),
            "median_t_cm": statistics.median(t) if n else math.inf,
            "median_r_deg": statistics.median(r) if n else math.inf,
            "recall_5cm_5deg": sum(1 for x, y in zip(t, r) if x < 5 and y < 5) / n if n else 0.0,
            "avg_median_t_cm": sum(m["median_t_cm"] for m in per_scene.values()) / len(per_scene),
            "avg_median_r_deg": sum(m["median_r_deg"] for m in per_scene.values()) / len(per_scene)}


def read_metrics(path: Path) -> dict | None:
    if not path.is_file():
        return None
    m = json.loads(path.read_text())

    def num(x):
        return float("inf") if x in ("inf", None) else float(x)

    return {"num_queries": m["num_queries"], "num_localized": m["num_localized"],
            "median_t_cm": num(m["median_t_cm"]), "median_r_deg": num(m["median_r_deg"]),
            "recall_5cm_5deg": m["recall"]["5cm_5deg"],
            "per_query": {k: {"t_cm": num(v["t_cm"]), "r_deg": num(v["r_deg"])} for k, v in m["per_query"].items()}}


def cell(t: float, r: float) -> str:
    """The paper's cell: median cm/deg, '-' where most views failed (an infinite median)."""
    return "-" if not (math.isfinite(t) and math.isfinite(r)) else f"{t:.2f}/{r:.2f}"


def markdown(rows: list[dict], scenes: list[str], key: str) -> str:
    head = ["variant", *scenes, "avg. median cm/°", "all: median cm/°", "recall 5 cm/5°", "localized"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        per, allm = row.get(key) or {}, row.get("all" if key == "scenes" else "all_refined")
        cells = [cell(per[s]["median_t_cm"], per[s]["median_r_deg"]) if s in per else "?" for s in scenes]
        if allm:
            cells += [cell(allm["avg_median_t_cm"], allm["avg_median_r_deg"]),
                      cell(allm["median_t_cm"], allm["median_r_deg"]), f"{100 * allm['recall_5cm_5deg']:.1f}%",
                      f"{allm['num_localized']}/{allm['num_queries']}"]
        else:
            cells += ["?"] * 4
        lines.append("| " + " | ".join([VARIANTS[row["variant"]][1], *cells]) + " |")
    return "\n".join(lines) + "\n"


def json_safe(o):
    if isinstance(o, dict):
        return {k: json_safe(v) for k, v in o.items()}
    if isinstance(o, list):
        return [json_safe(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return "inf"
    return o


# ---------------------------------------------------------------- main

def main(argv=None) -> int:
    a = parse_args(argv)
    out = a.output
    if "frozen_2d_encoder" in a.variants and not a.backbone_weights:
        say("note: frozen_2d_encoder without --backbone-weights freezes a random backbone, not the paper's "
            "ImageNet one")
    scenes = {s.name: test_views(s, out, write=not a.dry_run) for s in a.scenes}
    models = {s.name: [s] for s in a.scenes} if a.mode == "single" else {"multi": list(a.scenes)}
    rows, failed = [], False
    for variant in a.variants:
        row = {"variant": variant, "label": VARIANTS[variant][1], "flags": VARIANTS[variant][0], "scenes": {},
               "stages": {}}
        for model, specs in models.items():
            run_dir = out / variant / model
            row["stages"][f"train {model}"] = st = train(a, variant, specs, run_dir)
            if st == "failed":
                continue
            ckpt = checkpoint(a, run_dir)
            for spec in specs:
                loc_dir = run_dir / "localize" / spec.name
                row["stages"][f"localize {spec.name}"] = localize(a, ckpt, scenes[spec.name], loc_dir)
                for key, name in (("scenes", "metrics_pnp.json"), ("scenes_refined", "metrics.json")):
                    m = None if a.dry_run or (key == "scenes_refined" and a.refine_iterations == 0) \
                        else read_metrics(loc_dir / name)
                    if m is not None:
                        row.setdefault(key, {})[spec.name] = m
        stages = set(row["stages"].values())
        failed |= "failed" in stages
        row["status"] = ("failed" if "failed" in stages else "trained" if "trained" in stages
                         else "localized" if "localized" in stages else "finished before")
        for key, all_key in (("scenes", "all"), ("scenes_refined", "all_refined")):
            if len(row.get(key) or {}) == len(scenes):
                row[all_key] = summarise(row[key])
        for per in (row.get("scenes") or {}, row.get("scenes_refined") or {}):
            for m in per.values():
                m.pop("per_query")
        rows.append(row)
    if a.dry_run:
        return 0
    names = list(scenes)
    md = (f"Ablations (paper Table 5): median translation/rotation error (cm/°) per scene, before pose refinement; "
          f"preset {a.preset}, {a.mode}-scene training.\n\n" + markdown(rows, names, "scenes"))
    if a.refine_iterations > 0:
        md += f"\nAfter {a.refine_iterations} GS-CPR iterations:\n\n" + markdown(rows, names, "scenes_refined")
    result = {"rows": json_safe(rows), "scenes": names, "settings": {k: (str(v) if isinstance(v, Path) else v)
                                                                   for k, v in vars(a).items() if k != "scenes"}}
    result["settings"]["scenes"] = [str(s) for s in a.scenes]
    out.mkdir(parents=True, exist_ok=True)
    (out / "ablation.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "ablation.md").write_text(md)
    if a.json:
        say(md)
        print(json.dumps(result, indent=2))
    else:
        print(md)
    say(f"table: {out / 'ablation.md'}, {out / 'ablation.json'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
