"""``demo``: a small synthetic room, its test views localized, the metrics printed.

The scene is made once and reused from the cache folder. With a trained model the real pipeline runs
(match -> pnp -> refine); without one (``oracle=True``) the matches come from the ground truth, which checks
pnp, refine and evaluate but not the network, and the output says so.
"""
from __future__ import annotations

from pathlib import Path

DEMO_SCENE = dict(kind="room", seed=0, num_gaussians=100_000, num_train=4, num_test=10)


def cache_dir() -> Path:
    import os

    d = os.environ.get("GSVISLOC_CACHE_DIR")
    base = Path(d) if d and d != "off" else Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "gsvisloc"
    return base / "demo"


def run(work: str | Path | None = None, model: str | Path | None = None, oracle: bool = False,
        refine_iterations: int = 3, log=print) -> dict:
    import json

    from . import evaluate, localize, pnp, prep_gs, refine, synth
    from .geometry import read_poses, read_queries
    from .oracle import oracle_matches

    work = Path(work) if work else cache_dir()
    scene_dir = work / "scene"
    if not (scene_dir / "synth.json").is_file():
        log(f"making the demo scene in {scene_dir} (once; later runs reuse it)")
        synth.run(synth.preset("default", **DEMO_SCENE), scene_dir, overwrite=True)
    queries = read_queries(scene_dir / "queries_with_intrinsics.txt")
    gt = {n: r.matrix() for n, r in read_poses(scene_dir / "gt_test.txt").items()}
    out = work / ("oracle" if oracle else "run")
    if oracle:
        log("ORACLE MATCHES: the 3D-2D matches are made from the ground-truth poses (with noise and 20% outliers),"
            " not by the network; this checks pnp, refine and evaluate only.")
        scene_h5 = prep_gs.run(prep_gs.PrepConfig(), scene_dir / "scene.ply", out / "scene.h5")
        m = oracle_matches(scene_h5, queries, gt, out / "matches.h5")
        poses = pnp.run(pnp.PnPConfig(), m, out / "poses.h5", out / "poses_pnp.txt")
        final = poses
        if refine_iterations:
            final = refine.run(refine.RefineConfig(iterations=refine_iterations), poses, scene_dir / "scene.ply",
                               scene_dir / "images", out / "refined.h5", poses_txt=out / "poses.txt")
    else:
        paths = localize.run(localize.LocalizeConfig(refine_iterations=refine_iterations), scene_dir / "scene.ply",
                             queries, scene_dir / "images", model, out)
        poses, final = paths["poses"], paths.get("refined", paths["poses"])
    before = evaluate.run(evaluate.EvalConfig(), poses, scene_dir / "gt_test.txt", scene_name="demo room (pnp)")
    after = evaluate.run(evaluate.EvalConfig(), final, scene_dir / "gt_test.txt", out / "metrics.json",
                         plot=out / "cdf.png", scene_name="demo room")
    return {"oracle": oracle, "work": str(work), "pnp": before, "final": after, "metrics": str(out / "metrics.json"),
            "plot": str(out / "cdf.png"), "model": None if oracle else str(model),
            "scene": json.loads((scene_dir / "synth.json").read_text())["counts"]}
