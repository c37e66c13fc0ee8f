"""``gsvisloc localize`` and ``gsvisloc merge``."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from .app import (DebugOpt, DeviceOpt, JsonOpt, MaxPixelsOpt, OverwriteOpt, QuietOpt, SceneSamplesOpt,
                  ThresholdOpt, app, guarded, parse_image_size, query_set)
from .weights import resolve_model


@app.command("localize")
@guarded("localize")
def localize_cmd(
    scene: Path = typer.Option(..., "--scene", help="The 3DGS (.ply, .splat or INRIA output folder; with --map "
                                                    "render also a scene folder, whose cameras the map renders)."),
    query: Optional[Path] = typer.Option(None, "--query", help="One query image."),
    camera: Optional[str] = typer.Option(None, "--camera", help="Its camera 'MODEL W H params...' (else EXIF, "
                                                                "else a 60 degree field of view)."),
    queries: Optional[Path] = typer.Option(None, "--queries", help="hloc query list 'name MODEL W H params...'."),
    images: Optional[Path] = typer.Option(None, "--images", help="Folder the query names are relative to."),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="Model checkpoint (NAME.safetensors + "
                                                                     "NAME.json; default: the shipped model)."),
    map_kind: str = typer.Option("network", "--map", help="network: the trained model's matches; render: no "
                                 "training, SIFT features of 3DGS renders lifted with their depth (see encode-scene "
                                 "--map render)."),
    map_views: str = typer.Option("auto", "--map-views", help="--map render: auto (the scene folder's cameras, else "
                                  "sampled), orbit, inside, or a scene folder whose training cameras are rendered."),
    map_extra_views: int = typer.Option(300, "--map-extra-views", min=0, help="--map render: sampled views added "
                                        "to the cameras' (views where no photo was taken)."),
    output: Path = typer.Option(..., "--output", "-o", help="Output folder (every stage's artifact, poses.txt)."),
    refine_iterations: int = typer.Option(3, help="GS-CPR iterations (0: PnP poses only)."),
    visibility_passes: int = typer.Option(2, help="PnP solved again this many times on the matches whose scene "
                                          "point the 3DGS shows at the latest pose (see pnp --scene; 0: PnP on "
                                          "every match)."),
    retry_samples: int = typer.Option(4, help="A second hypothesis for the views refinement cannot verify: match "
                                      "them again against the scene encoded as this many subsamples, solve and "
                                      "refine; kept where refinement accepts it (0: no retry). A view still "
                                      "unverified keeps its pose and says why."),
    guided: bool = typer.Option(True, "--guided/--no-guided", help="Match again around the PnP poses (the "
                                "network's fine level places each point the 3DGS shows there in the cell the pose "
                                "projects it to; with --map render each keypoint is matched among the map points "
                                "the 3DGS shows there that project near it) and solve PnP again; refinement starts "
                                "from these poses (poses_guided.txt; poses_pnp.txt keeps the first PnP's)."),
    threshold: Optional[float] = ThresholdOpt,
    fine_readout: Optional[str] = typer.Option(None, "--fine-readout", help="A fine match's position: mean (the "
                                               "heatmap's expectation) or peak (near its maximum); default: the "
                                               "model's."),
    image_size: Optional[str] = typer.Option(None, help="Network input WxH (default: the model's; e.g. 240x320 "
                                                        "for portrait queries to a 320x240 model)."),
    shard: Optional[str] = typer.Option(None, help="K/N: only every N-th query by sorted name, from K (0-based)."),
    gt: Optional[Path] = typer.Option(None, "--gt", help="Ground truth to evaluate against (COLMAP, hloc, "
                                                         "transforms.json)."),
    viz: Optional[Path] = typer.Option(None, "--viz", help="Write per-query pictures (see refine --viz)."),
    oracle_matches: bool = typer.Option(False, "--oracle-matches", help="Matches made from the --gt poses instead "
                                        "of the network (checks the rest of the chain; needs no model)."),
    scene_samples: int = SceneSamplesOpt,
    max_image_pixels: int = MaxPixelsOpt,
    device: str = DeviceOpt, overwrite: bool = OverwriteOpt, json_out: bool = JsonOpt, quiet: bool = QuietOpt,
    debug: bool = DebugOpt,
):
    """The whole chain: prep-gs, encode-scene, match, pnp, refine; cached and resumable in OUTPUT."""
    from rich.table import Table

    from stages import localize, match, pnp
    from stages.errors import InputError

    from .console import err, print_json, warn

    qdict, folder = query_set(query, queries, images, camera, max_image_pixels, quiet)
    if oracle_matches and gt is None:
        raise InputError("--oracle-matches needs --gt (the poses the matches are made from)")
    if map_kind == "render" and model is not None:
        raise InputError("--map render uses no model: leave out --model")
    if not oracle_matches and map_kind != "render":
        model = resolve_model(model)
    w, h = parse_image_size(image_size)
    cfg = localize.LocalizeConfig(refine_iterations=refine_iterations, threshold=threshold, image_width=w,
                                  image_height=h, device=device, max_image_pixels=max_image_pixels,
                                  fine_readout=fine_readout, scene_samples=scene_samples,
                                  visibility_passes=visibility_passes, guided=guided, retry_samples=retry_samples,
                                  map=map_kind, map_views=map_views, map_extra_views=map_extra_views)
    oracle_gt = None
    if oracle_matches:
        from stages import evaluate

        oracle_gt = evaluate.load_gt(gt)
        if not quiet:
            warn("ORACLE MATCHES: the 3D-2D matches are made from the --gt poses, not by the network")
    paths = localize.run(cfg, scene, qdict, folder, None if oracle_matches or map_kind == "render" else model, output,
                         shard=match.parse_shard(shard), overwrite=overwrite, viz_dir=viz, oracle_gt=oracle_gt)
    final = paths.get("refined", paths["poses"])
    res, first = pnp.read_results(final), pnp.read_results(paths["poses"])
    timing = localize.read_timing(paths["timing"])
    summary = {"poses_txt": str(paths["poses_txt"]), "artifacts": {k: str(v) for k, v in paths.items()},
               "timing": timing,
               "queries": {n: {"success": r["success"], "reason": r["reason"], "retry": r["retry"],
                               "pnp_inliers": first[n]["num_inliers"],
                               "refine_inliers": r["num_inliers"] if "refined" in paths else None}
                           for n, r in res.items()}}
    if gt is not None:
        from stages import evaluate

        names = sorted(res)  # this run's queries (this shard's with --shard), failures included
        m = evaluate.run(evaluate.EvalConfig(), final, gt, output / "metrics.json", names, plot=output / "cdf.png")
        summary["metrics"] = {}
        for key, art in (("pnp", "poses"), ("guided", "poses_guided")):  # before refinement: first and guided PnP
            if art in paths:
                m0 = evaluate.run(evaluate.EvalConfig(), paths[art], gt, output / f"metrics_{key}.json", names)
                summary["metrics"][key] = evaluate._json_safe({k: v for k, v in m0.items() if k != "per_query"})
        summary["metrics"]["final"] = evaluate._json_safe({k: v for k, v in m.items() if k != "per_query"})
        for n, q in summary["queries"].items():
            q.update(t_cm=m["per_query"][n]["t_cm"], r_deg=m["per_query"][n]["r_deg"])
    if not quiet:
        qs = summary["queries"].values()
        unverified = sum(q["success"] and not localize.verified(q) for q in qs)
        t = Table(title=f"localize: {sum(q['success'] for q in qs)}/{len(res)} localized"
                        + (f", {unverified} of them unverified (see status)" if unverified else "")
                        + f" -> {paths['poses_txt']}", title_justify="left")
        for c in ("query", "pnp inliers", "refine inliers", "status") + (("error",) if gt is not None else ()):
            t.add_column(c)
        for n, q in summary["queries"].items():
            row = [n, str(q["pnp_inliers"]), str(q["refine_inliers"] if q["refine_inliers"] is not None else "-"),
                   "ok" if localize.verified(q) else q["reason"]]
            if gt is not None:
                row.append(f"{q['t_cm']:.2f} cm / {q['r_deg']:.2f}°")
            t.add_row(*row)
        err.print(t)
        err.print(f"{timing['queries']} queries in {timing['total_s']:.1f} s: {timing['per_query_s']:.2f} s a query"
                  + (f", after the scene's one-off preparation ({timing['preparation_s']:.1f} s)"
                     if timing["preparation_s"] >= 0.05 else ""), soft_wrap=True)
        if gt is not None:
            for k, mm in summary["metrics"].items():
                err.print(f"{k}: median {mm['median_t_cm']} cm / {mm['median_r_deg']}°, "
                          f"{100 * mm['recall']['5cm_5deg']:.1f}% within 5 cm / 5°", soft_wrap=True)
    if json_out:
        print_json(summary)


@app.command("merge")
@guarded("merge")
def merge_cmd(
    inputs: List[Path] = typer.Argument(..., help="Sharded matches/poses files of one scene."),
    output: Path = typer.Option(..., "--output", "-o", help="The merged file (poses also get OUTPUT.txt)."),
    json_out: bool = JsonOpt, quiet: bool = QuietOpt, debug: bool = DebugOpt,
):
    """Join the outputs of `--shard K/N` runs into one file."""
    from stages import localize
    from stages.artifacts import open_h5, query_names

    from .console import err, print_json

    path = localize.merge(inputs, output)
    import h5py

    with h5py.File(path) as f:
        fmt = str(f.attrs["format"])
    with open_h5(path, fmt) as f:
        n = len(query_names(f))
    if not quiet:
        err.print(f"merged {len(inputs)} files, {n} queries -> {path}")
    if json_out:
        print_json({"output": str(path), "num_queries": n, "inputs": [str(p) for p in inputs]})
