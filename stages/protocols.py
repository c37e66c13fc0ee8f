"""The paper's evaluation protocols, chaining the stages as a user would (``scripts/protocol_*.py``).

- single-scene (Tables 1 and 2): one model per scene, trained on its training views, tested on its queries;
- multi-scene (Table 3): one coarse-only model trained on every scene, tested on each scene's queries;
- cross-scene (Table 4): one model trained on some scenes, validated on others, tested on scenes it never saw.

A scene is a folder written by ``gsvisloc dataset`` (or ``gsvisloc synth``) holding the user's 3DGS as
``scene.ply``. Every step runs the ``gsvisloc`` command line in a subprocess and leaves its artifacts under
``OUT``: ``OUT/<run>/`` (training run; resumed when it holds a checkpoint, skipped when ``train.json`` says
it finished) and ``OUT/<run>/localize/<scene>/`` (localize's cached, resumable outputs). Rerunning a
protocol continues where it stopped. The table gives, per scene, median cm/deg before and after refinement
and recall at 5 cm / 5 deg, then their average, as the paper reports them.
"""
from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .errors import InputError


def _cli(args: Sequence[str | Path], log: Callable[[str], None]) -> str:
    cmd = [sys.executable, "-m", "gsvisloc_cli", *map(str, args)]
    log("$ gsvisloc " + " ".join(map(str, args)))
    p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if p.returncode != 0:
        tail = (p.stderr.strip().splitlines() or ["(no message)"])[-1]
        raise InputError(f"'gsvisloc {args[0]}' failed with exit code {p.returncode}: {tail}")
    return p.stdout


@dataclass(frozen=True)
class QuerySet:
    """Queries of a scene scored together: an hloc query list and its ground truth. ``depth`` (scene units), when
    known, makes the translation thresholds shares of it (a capture in SfM units)."""
    name: str
    queries: Path
    gt: Path
    depth: float | None = None


# (name, query list, ground truth) a scene folder may hold; the real capture's README names its median depth
SET_FILES = (("other-path", "queries_other_path.txt", "gt_other_path.txt"),
             ("same-path", "queries_with_intrinsics.txt", "gt_test.txt"),
             ("query", "queries_with_intrinsics.txt", "gt_query.txt"))


def query_sets(scene: Path) -> list[QuerySet]:
    """The query sets of a scene folder: views on another path (``queries_other_path.txt``, ``gt_other_path.txt``:
    ``scripts/user_scene.py`` writes them from ``synth --test-views N``), the held-out views of the training path
    (``queries_with_intrinsics.txt``, ``gt_test.txt``) and a capture's query photos (``gt_query.txt``; with
    ``info.json``'s ``sfm_median_depth``, scored relative to it)."""
    depth = None
    info = scene / "info.json"
    if info.is_file():
        depth = json.loads(info.read_text()).get("sfm_median_depth")
    synth_out = (scene / "synth.json").is_file()  # gsvisloc synth's own folder: its test views are another path
    out = [QuerySet("other-path" if synth_out and g == "gt_test.txt" else name, scene / q, scene / g, depth)
           for name, q, g in SET_FILES if (scene / q).is_file() and (scene / g).is_file()]
    if not out:
        raise InputError("scene folder has no query set (queries_with_intrinsics.txt with gt_test.txt or gt_query.txt, "
                         "or queries_other_path.txt with gt_other_path.txt)", scene)
    return out


def set_summary(m: dict, depth: float | None, reasons: dict[str, str] | None = None) -> dict:
    """What a learning curve reports of a query set's metrics: medians, recalls and the views off by much ("far"),
    and of those how many came with no reason (``reasons``: a query's failure or unverified note, "" for none).
    Metric scenes: cm, recall at 5 cm/5° and 10 cm/10°, far beyond 1 m. With ``depth``: translation in % of it,
    recall at 2.5 %/2.5° and 1 %/1°, far beyond 20 %."""
    names = list(m["per_query"])
    t = np.array([float(m["per_query"][n]["t_cm"]) for n in names], float)
    r = np.array([float(m["per_query"][n]["r_deg"]) for n in names], float)
    if depth:
        t = t / depth  # cm of scene units (units_per_metre 1) -> % of the depth
    loose, tight, far = (2.5, 1.0, 20.0) if depth else (5.0, 10.0, 100.0)
    off = t > far
    silent = sum(1 for n, o in zip(names, off) if o and reasons is not None and not reasons.get(n, ""))
    return {"unit": "% of depth" if depth else "cm", "n": len(t), "median_t": float(np.median(t)),
            "median_r_deg": float(np.median(r)), "recall": float(np.mean((t < loose) & (r < loose))),
            "recall_tight": float(np.mean((t < tight) & (r < tight))), "far": int(off.sum()), "far_silent": silent,
            "thresholds": "2.5 %/2.5°, 1 %/1°, far > 20 %" if depth else "5 cm/5°, 10 cm/10°, far > 1 m"}


def check_scene(scene: Path) -> Path:
    for need in ("scene.ply", "queries_with_intrinsics.txt", "gt_test.txt"):
        if not (scene / need).is_file():
            hint = " (train a 3DGS on the folder's images/ + sparse/0 and save it there)" if need == "scene.ply" else ""
            raise InputError(f"scene folder has no {need}{hint}", scene)
    return scene


def train(scenes: Sequence[Path], run_dir: Path, mode: str, train_args: Sequence[str],
          test_scenes: Sequence[Path] = (), log: Callable[[str], None] = print) -> Path:
    """Train (or resume, or skip when finished); returns the checkpoint to localize with."""
    done = run_dir / "train.json"
    if not done.is_file():
        args: list = ["train", "--mode", mode, "-o", run_dir, "--json", "-q"]
        for s in scenes:
            args += ["--scenes", s]
        for s in test_scenes:
            args += ["--test-scenes", s]
        args += list(train_args)
        if (run_dir / "last.safetensors").is_file():
            args.append("--resume")
        out = json.loads(_cli(args, log))
        if out.get("stopped") == "done":
            done.write_text(json.dumps(out, indent=2) + "\n")
        else:
            log(f"training stopped early ({out.get('stopped')}); rerun to continue it")
    best = run_dir / "best.safetensors"
    return best if best.is_file() else run_dir / "last.safetensors"


def localize(scene: Path, model: Path | None, out: Path, localize_args: Sequence[str],
             log: Callable[[str], None] = print, query_set: QuerySet | None = None) -> dict:
    """Localize a scene's queries (``query_set``, default queries_with_intrinsics.txt against gt_test.txt) with
    ``model``, or with the training-free render map of the scene folder's cameras when ``model`` is None; ->
    {'pnp': metrics, 'guided': metrics (unless --no-guided), 'refined': metrics}."""
    from .evaluate import EvalConfig, run as evaluate

    if query_set is None:
        check_scene(scene)
        query_set = QuerySet("same-path", scene / "queries_with_intrinsics.txt", scene / "gt_test.txt")
    how = ["--scene", scene, "--map", "render"] if model is None else ["--scene", scene / "scene.ply", "-m", model]
    _cli(["localize", *how, "--queries", query_set.queries, "--images", scene / "images", "-o", out, "-q",
          *localize_args], log)
    res = {}
    for key, poses in (("pnp", out / "poses_pnp.txt"), ("guided", out / "poses_guided.txt"),
                       ("refined", out / "poses.txt")):
        if poses.is_file():
            res[key] = evaluate(EvalConfig(), poses, query_set.gt, out / f"metrics_{key}.json",
                                queries=query_set.queries, scene_name=scene.name)
    return res


def _cell(m: dict | None) -> str:
    if m is None:
        return "-"
    return f"{m['median_t_cm']:.1f}/{m['median_r_deg']:.2f}"


def table(results: dict[str, dict], title: str) -> tuple[str, dict]:
    """A markdown table (scene | before refine | after refine | recall 5cm/5deg) with the average row, and
    the same numbers as a dict."""
    rows = [f"### {title}", "", "| scene | PnP cm/° | refined cm/° | recall 5 cm/5° (refined) |", "|---|---|---|---|"]
    summary = {}
    for name, r in results.items():
        p, f = r.get("pnp"), r.get("refined")
        rec = (f or p or {}).get("recall", {}).get("5cm_5deg", float("nan"))
        rows.append(f"| {name} | {_cell(p)} | {_cell(f)} | {100 * rec:.1f}% |")
        summary[name] = {k: {"median_t_cm": v["median_t_cm"], "median_r_deg": v["median_r_deg"],
                             "recall_5cm_5deg": v["recall"]["5cm_5deg"]} for k, v in r.items()}
    if results:
        avg = {}
        for k in ("pnp", "refined"):
            ms = [r[k] for r in results.values() if k in r]
            if ms:
                avg[k] = {"median_t_cm": float(np.mean([m["median_t_cm"] for m in ms])),
                          "median_r_deg": float(np.mean([m["median_r_deg"] for m in ms])),
                          "recall": {"5cm_5deg": float(np.mean([m["recall"]["5cm_5deg"] for m in ms]))}}
        rec = (avg.get("refined") or avg.get("pnp") or {}).get("recall", {}).get("5cm_5deg", float("nan"))
        rows.append(f"| **average** | {_cell(avg.get('pnp'))} | {_cell(avg.get('refined'))} | {100 * rec:.1f}% |")
        summary["average"] = {k: {"median_t_cm": v["median_t_cm"], "median_r_deg": v["median_r_deg"],
                                  "recall_5cm_5deg": v["recall"]["5cm_5deg"]} for k, v in avg.items()}
    return "\n".join(rows) + "\n", summary


def _finish(out: Path, name: str, title: str, results: dict, log) -> dict:
    md, summary = table(results, title)
    (out / f"{name}.md").write_text(md)
    from .evaluate import _json_safe

    (out / f"{name}.json").write_text(json.dumps(_json_safe(summary), indent=2) + "\n")  # inf as "inf", as metrics.json
    log(md)
    return summary


def _coarse_only(train_args: Sequence[str]) -> list[str]:
    """The paper trains its multi- and cross-scene models without the fine level: a coarse-only model
    (``--coarse-only``: no fine heads, matches at cell centres), unless the flags choose a fine setting."""
    if any(a in ("--fine", "--no-fine", "--coarse-only") for a in train_args):
        return list(train_args)
    return ["--coarse-only", *train_args]


def single_scene(scenes: Sequence[Path], out: Path, train_args: Sequence[str] = (),
                 localize_args: Sequence[str] = (), log=print) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for s in map(Path, scenes):
        check_scene(s)
        model = train([s], out / s.name, "single", train_args, log=log)
        results[s.name] = localize(s, model, out / s.name / "localize" / s.name, localize_args, log)
    return _finish(out, "single_scene", "Single-scene models (paper Tables 1 and 2)", results, log)


def multi_scene(scenes: Sequence[Path], out: Path, train_args: Sequence[str] = (),
                localize_args: Sequence[str] = (), log=print) -> dict:
    """One model over every scene; coarse-only (as the paper trains it) unless ``train_args`` says otherwise."""
    out.mkdir(parents=True, exist_ok=True)
    scenes = [check_scene(Path(s)) for s in scenes]
    args = _coarse_only(train_args)
    model = train(scenes, out / "multi", "multi", args, log=log)
    results = {s.name: localize(s, model, out / "multi" / "localize" / s.name, localize_args, log) for s in scenes}
    return _finish(out, "multi_scene", "Multi-scene model (paper Table 3)", results, log)


def cross_scene(train_scenes: Sequence[Path], val_scenes: Sequence[Path], test_scenes: Sequence[Path], out: Path,
                train_args: Sequence[str] = (), localize_args: Sequence[str] = (), log=print) -> dict:
    """Train on ``train_scenes`` (validated on ``val_scenes``), test on ``test_scenes`` (never seen)."""
    out.mkdir(parents=True, exist_ok=True)
    train_scenes = [Path(s) for s in train_scenes]
    test_scenes = [check_scene(Path(s)) for s in test_scenes]
    overlap = {s.resolve() for s in train_scenes} & {s.resolve() for s in test_scenes}
    if overlap:
        raise InputError(f"cross-scene test scenes must not be trained on: {', '.join(sorted(map(str, overlap)))}")
    args = _coarse_only(train_args)
    model = train(train_scenes, out / "cross", "cross", args, test_scenes=[Path(s) for s in val_scenes], log=log)
    results = {s.name: localize(s, model, out / "cross" / "localize" / s.name, localize_args, log) for s in test_scenes}
    return _finish(out, "cross_scene", "Cross-scene generalization (paper Table 4)", results, log)


def read_scene_list(path: Path) -> list[Path]:
    """A text file of scene folders, one per line (relative to the file's folder), '#' comments."""
    if not path.is_file():
        raise InputError("scene list not found", path)
    out = []
    for line in path.read_text().splitlines():
        s = line.split("#", 1)[0].strip()
        if s:
            p = Path(s)
            out.append(p if p.is_absolute() else path.parent / p)
    return out
