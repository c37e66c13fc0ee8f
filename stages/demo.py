"""``demo``: the demo room's held-out views localized, the metrics printed before and after refinement.

The demo room is ``gsvisloc synth --kind room --seed 0 --gaussians 100000 --views 150``: its 150 mapping views
(``train/000.png`` ... ``train/149.png``) are what ``scripts/demo_model.sh`` trains the demo room's model on,
holding out every 8th by sorted name (19 views), as 3DGS papers and ``gsvisloc train`` split a scene. Those 19
held-out views are the demo's queries: the model never trained on them (its training only logged a validation
figure on them; the shipped checkpoint is the last, not one selected on them). The scene is made once into the
cache folder, rendering only those 19 views (synth draws the Gaussians and each path from separate streams, so
this is the same ``scene.ply`` and the same images as the full synth scene).

The network's real pipeline runs (match -> pnp -> refine) with the model given: the CLI passes the demo room's
single-scene model, or with ``--unseen`` the shipped default model (a single-scene model of another room, so
a zero-shot figure; ``with_render_map`` adds the training-free render map's figures, its views sampled from the
3DGS alone, :mod:`stages.render_map`). With ``oracle=True`` the matches come from the ground truth, which checks
pnp, refine and evaluate but not the network, and the output says so.
"""
from __future__ import annotations

import json
from pathlib import Path

DEMO_SCENE = dict(kind="room", seed=0, num_gaussians=100_000, num_train=150, num_test=1)
SCENE_VERSION = 2  # 1: the first demo (4 train + 10 test-path views of the same room)


def cache_dir() -> Path:
    import os

    d = os.environ.get("GSVISLOC_CACHE_DIR")
    base = Path(d) if d and d != "off" else Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "gsvisloc"
    return base / "demo"


def held_out(num_views: int) -> list[int]:
    """Indices of the mapping views held out of training: every 8th by sorted name, from the first."""
    return list(range(0, num_views, 8))


def make_scene(scene_dir: Path) -> Path:
    """Write ``scene.ply``, the held-out views' images, ``queries_with_intrinsics.txt``, ``gt_test.txt`` and
    ``demo.json`` (last: a folder without it is remade)."""
    import shutil

    from . import synth
    from .artifacts.atomic import atomic_path
    from .gaussians import write_ply
    from .geometry import rigid_from_matrix, write_poses, write_queries
    from .raster import render
    from .raster.views import write_image

    if scene_dir.exists():
        shutil.rmtree(scene_dir)
    scene_dir.mkdir(parents=True)
    cfg = synth.preset("default", **DEMO_SCENE)
    scene, (train, _), _ = synth.build(cfg)
    g = scene.gaussians
    write_ply(scene_dir / "scene.ply", g)
    cam = cfg.camera()
    names = [f"train/{i:03d}.png" for i in range(cfg.num_train)]
    views = {names[i]: train[i] for i in held_out(cfg.num_train)}
    for name, P in views.items():
        write_image(scene_dir / "images" / name, render(g, cam, P).rgb_HW3)
    write_queries(scene_dir / "queries_with_intrinsics.txt", {n: cam for n in views})
    write_poses(scene_dir / "gt_test.txt", {n: rigid_from_matrix(P) for n, P in views.items()})
    with atomic_path(scene_dir / "demo.json") as tmp:
        tmp.write_text(json.dumps({"version": SCENE_VERSION, "synth": DEMO_SCENE, "queries": list(views),
                                   "gaussians": len(g)}, indent=2) + "\n")
    return scene_dir


def _scene_ok(scene_dir: Path) -> bool:
    try:
        return json.loads((scene_dir / "demo.json").read_text()).get("version") == SCENE_VERSION
    except (OSError, ValueError):
        return False


def _settings_digest() -> str:
    """8 hex digits of the default settings of every stage the demo runs."""
    import hashlib
    from dataclasses import asdict

    from . import encode_scene, localize, match, pnp, prep_gs, refine

    cfgs = [prep_gs.PrepConfig(), encode_scene.EncodeConfig(), match.MatchConfig(), pnp.PnPConfig(),
            refine.RefineConfig(), localize.LocalizeConfig()]
    text = json.dumps([asdict(c) for c in cfgs], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:8]


def run(work: str | Path | None = None, model: str | Path | None = None, oracle: bool = False,
        refine_iterations: int = 3, log=print, with_render_map: bool = False) -> dict:
    from . import evaluate, localize, pnp, prep_gs, refine
    from .geometry import read_poses, read_queries
    from .oracle import oracle_matches

    work = Path(work) if work else cache_dir()
    scene_dir = work / "scene"
    if not _scene_ok(scene_dir):
        log(f"making the demo scene in {scene_dir} (once; later runs reuse it)")
        make_scene(scene_dir)
    queries = read_queries(scene_dir / "queries_with_intrinsics.txt")
    gt = {n: r.matrix() for n, r in read_poses(scene_dir / "gt_test.txt").items()}
    # one folder per model and per version of the stages' default settings: the cached artifacts name the model
    # and the settings they were made with, and a resumed stage refuses artifacts of other settings, so a demo
    # rerun after an upgrade that changed a default starts a new folder instead of failing
    if oracle:
        out = work / f"oracle_{_settings_digest()}"
    else:
        from .artifacts import sha256_file

        out = work / f"run_{sha256_file(model)[:12]}_{_settings_digest()}"
    if oracle:
        log("ORACLE MATCHES: the 3D-2D matches are made from the ground-truth poses (with noise and 20% outliers),"
            " not by the network; this checks pnp, refine and evaluate only.")
        scene_h5 = prep_gs.run(prep_gs.PrepConfig(), scene_dir / "scene.ply", out / "scene.h5")
        m = oracle_matches(scene_h5, queries, gt, out / "matches.h5")
        poses = pnp.run(pnp.PnPConfig(), m, out / "poses.h5", out / "poses_pnp.txt", scene=scene_dir / "scene.ply")
        final = poses
        if refine_iterations:
            final = refine.run(refine.RefineConfig(iterations=refine_iterations), poses, scene_dir / "scene.ply",
                               scene_dir / "images", out / "refined.h5", poses_txt=out / "poses.txt")
    else:
        paths = localize.run(localize.LocalizeConfig(refine_iterations=refine_iterations), scene_dir / "scene.ply",
                             queries, scene_dir / "images", model, out)
        poses, final = paths["poses"], paths.get("refined", paths.get("poses_guided", paths["poses"]))
    before = evaluate.run(evaluate.EvalConfig(), poses, scene_dir / "gt_test.txt", out / "metrics_pnp.json",
                          scene_name="demo room (pnp)")
    guided = None if oracle or "poses_guided" not in paths else evaluate.run(
        evaluate.EvalConfig(), paths["poses_guided"], scene_dir / "gt_test.txt", out / "metrics_guided.json",
        scene_name="demo room (guided pnp)")
    after = evaluate.run(evaluate.EvalConfig(), final, scene_dir / "gt_test.txt", out / "metrics.json",
                         plot=out / "cdf.png", scene_name="demo room")
    info = json.loads((scene_dir / "demo.json").read_text())
    rendered = None
    if with_render_map:  # the training-free path beside the network: views sampled from the 3DGS alone
        log("render map: rendering views sampled in the room (no cameras, no training), then matching")
        rout = work / f"render_map_{_settings_digest()}"
        rp = localize.run(localize.LocalizeConfig(refine_iterations=refine_iterations, map="render"),
                          scene_dir / "scene.ply", queries, scene_dir / "images", None, rout)
        rendered = {"pnp": evaluate.run(evaluate.EvalConfig(), rp["poses"], scene_dir / "gt_test.txt",
                                        rout / "metrics_pnp.json", scene_name="demo room (render map, pnp)"),
                    "guided": None if "poses_guided" not in rp else evaluate.run(
                        evaluate.EvalConfig(), rp["poses_guided"], scene_dir / "gt_test.txt",
                        rout / "metrics_guided.json", scene_name="demo room (render map, guided pnp)"),
                    "final": evaluate.run(evaluate.EvalConfig(), rp.get("refined", rp["poses"]),
                                          scene_dir / "gt_test.txt", rout / "metrics.json",
                                          scene_name="demo room (render map)"),
                    "run_dir": str(rout)}
    return {"oracle": oracle, "render_map": rendered, "work": str(work), "run_dir": str(out), "pnp": before,
            "guided": guided, "final": after, "metrics": str(out / "metrics.json"),
            "plot": str(out / "cdf.png"), "model": None if oracle else str(model),
            "scene": {"gaussians": info["gaussians"], "queries": len(info["queries"])}}
