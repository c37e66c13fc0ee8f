"""Benchmark case ``localize`` (registered by scripts/bench.py): the whole chain as a user runs it.

    python3 scripts/bench.py localize --scene DIR --model CKPT [--set other-path] [--baseline REV]
                                      [--variant KEY=VALUE[,KEY=VALUE] ...]

``gsvisloc localize``'s chain (``stages.localize.run`` with its defaults) on one query set of a scene folder
(``stages.protocols.query_sets``: other-path, same-path or a capture's query photos), each run in a fresh process
(its peak RSS) that times every stage call: the one-off preparation (prep-gs, encode-scene, or the render map's
build) and the per-query stages (match, PnP, guided match, guided PnP, refine, retry), divided by the number of
queries. Accuracy on the same queries before (first and guided PnP) and after refinement, scored by this tree's
``evaluate``. ``--baseline REV`` runs the same on a git worktree of REV first, so that both are measured in one run
on one machine; ``--variant`` adds runs with LocalizeConfig fields changed (e.g. ``scene_samples=2``,
``guided=false``, ``refine_iterations=2``), each in its own output folder.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# the artifact each stage call writes (its output file's stem, shard suffix removed) -> the row's label
LABELS = {"scene": "prep-gs", "scene_feats": "encode-scene", "render_map": "render map build",
          "matches": "match", "poses": "pnp", "matches_guided": "guided match", "poses_guided": "guided pnp",
          "refined": "refine", "scene_feats_retry": "retry encode-scene", "matches_retry": "retry",
          "poses_retry": "retry", "refined_retry": "retry"}
PREP = ("prep-gs", "encode-scene", "retry encode-scene", "render map build")  # once a scene


def parse_variant(text: str) -> dict:
    """``KEY=VALUE[,KEY=VALUE]`` -> LocalizeConfig fields, values read as ``gsvisloc train --set`` reads them."""
    from gsvisloc_cli.cmd_train import setting_value

    out = {}
    for item in text.split(","):
        k, _, v = item.partition("=")
        if not k or not _:
            raise SystemExit(f"--variant {text!r}: expected KEY=VALUE[,KEY=VALUE]")
        out[k.strip()] = setting_value(v.strip())
    return out


def driver(tree: str, scene: str, model: str, queries: str, out: str, variant_json: str) -> None:
    """Run in a child process: localize with ``tree``'s code, every stage call timed; prints one JSON line."""
    sys.path.insert(0, tree)
    import resource

    from stages import encode_scene, localize, match, pnp, prep_gs, refine
    from stages.geometry import read_queries

    calls = []

    def wrap(mod, name="run"):
        orig = getattr(mod, name)

        def timed(*a, **k):
            paths = [x for x in (*a, k.get("output")) if isinstance(x, (str, Path)) and str(x).endswith(".h5")]
            t = time.perf_counter()
            r = orig(*a, **k)
            stem = Path(paths[-1]).name.split(".")[0] if paths else name
            calls.append((stem, time.perf_counter() - t))
            return r
        setattr(mod, name, timed)

    for m in (prep_gs, encode_scene, match, pnp, refine):
        wrap(m)
    try:
        from stages import render_map
    except ImportError:  # a tree from before the render map
        render_map = None
    if render_map is not None:
        wrap(render_map, "build")
        wrap(render_map, "match_run")
    fields = set(localize.LocalizeConfig.__dataclass_fields__)
    variant = json.loads(variant_json)
    unknown = sorted(set(variant) - fields)
    if unknown:
        print(json.dumps({"error": f"this tree's LocalizeConfig has no {', '.join(unknown)}"}))
        return
    cfg = localize.LocalizeConfig(**variant)
    _warm_up()
    qs = read_queries(queries)
    t = time.perf_counter()
    localize.run(cfg, Path(scene) if cfg.map == "render" else Path(scene) / "scene.ply", qs, Path(scene) / "images",
                 None if cfg.map == "render" else Path(model), Path(out))
    wall = time.perf_counter() - t
    print(json.dumps({"calls": calls, "wall": wall, "queries": len(qs),
                      "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def _warm_up() -> None:
    """Import torch and timm (about 3 s a process, which any command using the network pays once) and load (or
    compile, in a fresh worktree) the rasterizer's numba kernels before anything is timed."""
    import numpy as np
    import timm  # noqa: F401  (imports torch and torchvision)

    from stages.gaussians.random import random_gaussians
    from stages.geometry import parse_camera
    from stages.raster import render

    g, cam, pose = random_gaussians(64, 1, seed=0), parse_camera("PINHOLE 32 24 30 30 16 12"), \
        np.hstack([np.eye(3), [[0.0], [0.0], [3.0]]])
    render(g, cam, pose)
    for a in vars(g).values():  # localize's stages render a shared, read-only 3DGS: numba's other signature
        if isinstance(a, np.ndarray):
            a.setflags(write=False)
    render(g, cam, pose)
    try:
        from stages.raster import render_depth_at
    except ImportError:  # a tree from before it
        return
    render_depth_at(g, cam, pose, [[0, 0]])


def _run_one(tree: Path, scene: Path, model: str, qset, out: Path, variant: dict) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--driver", str(tree), str(scene), model,
           str(qset.queries), str(out), json.dumps(variant)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"localize ({tree}, {variant}) failed:\n{res.stderr[-3000:]}")
    d = json.loads(res.stdout.strip().splitlines()[-1])
    if "error" in d:
        raise SystemExit(d["error"])
    stages: dict[str, float] = {}
    for stem, sec in d["calls"]:
        label = LABELS.get(stem, stem)
        stages[label] = stages.get(label, 0.0) + sec
    d["stages"] = stages
    d["accuracy"] = _accuracy(scene, qset, out)
    return d


def _accuracy(scene: Path, qset, out: Path) -> dict:
    from stages.evaluate import EvalConfig, run as evaluate
    from stages.protocols import set_summary

    acc = {}
    for key, txt in (("pnp", "poses_pnp.txt"), ("guided", "poses_guided.txt"), ("refined", "poses.txt")):
        if (out / txt).is_file():
            m = evaluate(EvalConfig(), out / txt, qset.gt, out / f"metrics_{key}.json", queries=qset.queries,
                         scene_name=scene.name)
            acc[key] = set_summary(m, qset.depth)
    return acc


def _worktree(rev: str, parent: Path) -> Path:
    path = parent / f"baseline-{rev[:12]}"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-f", str(path), rev], check=True,
                   capture_output=True)
    return path


def bench_localize(args) -> str:
    sys.path.insert(0, str(ROOT))
    from stages.protocols import query_sets

    if not args.scene:
        raise SystemExit("localize case: --scene DIR (a scene folder with a query set) is needed")
    scene = Path(args.scene).resolve()
    sets = {q.name: q for q in query_sets(scene)}
    name = args.set or next(iter(sets))
    if name not in sets:
        raise SystemExit(f"--set {name!r}: the scene has {', '.join(sets)}")
    qset = sets[name]
    from gsvisloc_cli.weights import resolve_model

    model = str(resolve_model(Path(args.model) if args.model else None).resolve())
    runs = []
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        try:
            if args.baseline:
                base = _worktree(args.baseline, d)
                rev = subprocess.run(["git", "-C", str(base), "rev-parse", "--short", "HEAD"], capture_output=True,
                                     text=True).stdout.strip()
                runs.append((f"baseline {rev}, defaults", _run_one(base, scene, model, qset, d / "base", {})))
            rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                                 text=True).stdout.strip()
            dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True).stdout.strip()
            here = f"{rev}{'+changes' if dirty else ''}"
            variants = [{}] + [parse_variant(v) for v in (args.variant or [])]
            for i, v in enumerate(variants):
                label = ", ".join(f"{k}={x}" for k, x in v.items()) or "defaults"
                runs.append((f"{here}, {label}", _run_one(ROOT, scene, model, qset, d / f"run{i}", v)))
        finally:
            if args.baseline:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)],
                               capture_output=True)
    return _table(scene, qset, model, runs)


def _fmt_acc(a: dict | None) -> str:
    if not a:
        return "-"
    unit = "%" if a["unit"] != "cm" else " cm"
    return f"{100 * a['recall']:.0f} % ({a['median_t']:.2f}{unit})"


def _table(scene: Path, qset, model: str, runs: list) -> str:
    per_query = [s for s in ("match", "pnp", "guided match", "guided pnp", "refine", "retry")
                 if any(s in r["stages"] for _, r in runs)]
    prep = [s for s in PREP if any(s in r["stages"] for _, r in runs)]
    n = runs[0][1]["queries"]
    thr = "2.5 % of depth / 2.5°" if qset.depth else "5 cm / 5°"
    head = ["run", *(f"{s} (s)" for s in prep), *(f"{s} (s/query)" for s in per_query), "per query, steady (s)",
            "peak RSS (MB)", f"first PnP", "guided", "refined"]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, r in runs:
        st = r["stages"]
        steady = sum(st.get(s, 0.0) for s in per_query) / n
        cells = [label, *(f"{st.get(s, 0.0):.1f}" for s in prep), *(f"{st.get(s, 0.0) / n:.3f}" for s in per_query),
                 f"**{steady:.2f}**", f"{r['peak_rss_mb']:.0f}",
                 *(_fmt_acc(r["accuracy"].get(k)) for k in ("pnp", "guided", "refined"))]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join([f"### localize: the whole chain, {scene.name} {qset.name} ({n} queries), model "
                      f"{Path(model).parent.name}/{Path(model).name}", "",
                      f"Each run in a fresh process; times are wall-clock per stage call, per query = the stage's "
                      f"total over {n} queries (scene preparation apart). Accuracy: within {thr} (median).", "",
                      *rows])


if __name__ == "__main__":
    if len(sys.argv) == 8 and sys.argv[1] == "--driver":
        driver(*sys.argv[2:])
    else:
        raise SystemExit("run it through scripts/bench.py localize")
