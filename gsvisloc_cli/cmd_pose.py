"""``gsvisloc pnp`` and ``gsvisloc evaluate``."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .app import DebugOpt, JsonOpt, MaxPixelsOpt, OverwriteOpt, QuietOpt, app, guarded


@app.command("pnp")
@guarded("pnp")
def pnp_cmd(
    matches: Path = typer.Argument(..., metavar="MATCHES_H5", help="matches.h5 written by match."),
    output: Path = typer.Option(..., "--output", "-o", help="The poses.h5 to write (resumable)."),
    poses_txt: Optional[Path] = typer.Option(None, "--poses-txt", help="hloc poses file (default: OUTPUT with .txt)."),
    max_error: Optional[float] = typer.Option(None, help="RANSAC inlier threshold in original-image pixels (default: "
                                              "auto, 6 network pixels times the query's resize factor, 8 for a "
                                              "coarse-only model; 8 px for matches without a network size)."),
    min_inliers: int = typer.Option(6, help="Fewer inliers than this is a failure."),
    min_trials: int = typer.Option(1_000, help="RANSAC iterations at least, before its confidence may stop it "
                                   "(pycolmap's own 100 stops on a random one of a network's near-equal consensus "
                                   "sets; EXPERIMENTS.md)."),
    max_trials: int = typer.Option(10_000, help="RANSAC iterations at most."),
    seed: int = typer.Option(0, help="RANSAC seed (results are deterministic)."),
    scene: Optional[Path] = typer.Option(None, "--scene", help="The 3DGS (.ply or scene folder) the matches were "
                                         "made against: each pose is then solved again on the matches whose scene "
                                         "point the 3DGS shows at that pose (a depth render; no pixels are "
                                         "matched). Without it: PnP on every match."),
    visibility_passes: int = typer.Option(2, help="With --scene: how many times to render the depth at the latest "
                                          "pose and re-solve (0: off)."),
    visibility_tol: float = typer.Option(0.1, help="With --scene: a point is seen when its depth is within this "
                                         "share of the rendered depth."),
    overwrite: bool = OverwriteOpt, json_out: bool = JsonOpt, quiet: bool = QuietOpt, debug: bool = DebugOpt,
):
    """Solve each query's pose with LO-RANSAC PnP + refinement (pycolmap), with the query camera's model."""
    from stages import pnp

    from .console import err, kv_table, print_json, progress_bar

    cfg = pnp.PnPConfig(max_error=max_error, min_inliers=min_inliers, min_num_trials=min_trials,
                         max_num_trials=max_trials, seed=seed, visibility_passes=visibility_passes,
                         visibility_tol=visibility_tol)
    with progress_bar("solving poses", enabled=not quiet) as update:
        path = pnp.run(cfg, matches, output, poses_txt, overwrite=overwrite, progress=update, scene=scene)
    s = pnp.summary(path)
    if not quiet:
        err.print(kv_table(f"poses {path}", {"queries": s["num_queries"], "localized": s["num_localized"],
                                             "median inliers": f"{s['median_inliers']:.0f}",
                                             "hloc poses": str(poses_txt or path.with_suffix('.txt'))}))
    if json_out:
        print_json(s)


@app.command("evaluate")
@guarded("evaluate")
def evaluate_cmd(
    estimates: Path = typer.Argument(..., metavar="POSES", help="poses.h5 / refined.h5 or an hloc poses.txt."),
    gt: Path = typer.Option(..., "--gt", help="Ground truth: COLMAP model folder, hloc poses.txt or transforms.json."),
    output: Optional[Path] = typer.Option(None, "--output", "-o", help="metrics.json to write."),
    queries: Optional[Path] = typer.Option(None, "--queries", help="Evaluate these names (hloc list); missing "
                                           "ones count as failures. Default: every query of an hloc ground truth "
                                           "(as hloc scores); with a COLMAP or transforms.json ground truth, which "
                                           "holds training views too, the estimates' queries (and it says so)."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Write the error CDF as a PNG."),
    units_per_metre: float = typer.Option(1.0, help="Scene units in one metre (errors are reported in cm)."),
    scene_name: str = typer.Option("scene", help="Name of the scene in the table."),
    json_out: bool = JsonOpt, quiet: bool = QuietOpt, debug: bool = DebugOpt,
):
    """Median errors (cm, degrees) and recall at the usual thresholds against ground truth."""
    from rich.table import Table

    from stages import evaluate

    from .console import err, print_json

    m = evaluate.run(evaluate.EvalConfig(units_per_metre=units_per_metre), estimates, gt, output, queries, plot,
                     scene_name)
    if not quiet:
        t = Table(title=f"{scene_name}: {m['num_localized']}/{m['num_queries']} localized, median "
                        f"{m['median_t_cm']:.3g} cm / {m['median_r_deg']:.3g}°", title_justify="left")
        t.add_column("within")
        t.add_column("recall", justify="right")
        for tc, rd in evaluate.THRESHOLDS:
            t.add_row(f"< {tc} cm, {rd}°" if tc < 100 else f"< {tc / 100:g} m, {rd}°",
                      f"{100 * m['recall'][f'{tc}cm_{rd}deg']:.1f}%")
        err.print(t)
        err.print(f"scored: {m['query_set']}; {m['num_missing']} of them not in the estimates (failures)",
                  soft_wrap=True)
        for n in m["notes"]:
            err.print(f"note: {n}", soft_wrap=True)
    if json_out:
        print_json(evaluate._json_safe(m))


@app.command("refine")
@guarded("refine")
def refine_cmd(
    poses: Path = typer.Argument(..., metavar="POSES", help="poses.h5 from pnp, or any hloc poses.txt (with --queries)."),
    scene: Path = typer.Option(..., "--scene", help="The full 3DGS (.ply, .splat or INRIA output folder)."),
    images: Path = typer.Option(..., "--images", help="Folder the query names are relative to."),
    output: Path = typer.Option(..., "--output", "-o", help="The refined.h5 to write (resumable)."),
    queries: Optional[Path] = typer.Option(None, "--queries", help="hloc query list with the cameras."),
    poses_txt: Optional[Path] = typer.Option(None, "--poses-txt", help="hloc poses file (default: OUTPUT with .txt)."),
    iterations: int = typer.Option(3, help="Render-match-PnP iterations (paper: 3)."),
    matcher: str = typer.Option("sift", help="2D-2D matcher between query and render: sift, or loftr (kornia; "
                                              "needs --matcher-weights)."),
    matcher_weights: Optional[str] = typer.Option(None, "--matcher-weights", help="loftr: a local .safetensors "
                                                  "file of kornia's LoFTR weights (see stages/matchers/loftr.py)."),
    sift_contrast: float = typer.Option(0.01, help="sift: OpenCV's contrastThreshold (its own default 0.04 "
                                        "finds too few keypoints on plain walls to refine them; EXPERIMENTS.md)."),
    max_error: float = typer.Option(4.0, help="PnP inlier threshold in original-image pixels."),
    min_inliers: int = typer.Option(12, help="An iteration with fewer inliers keeps the previous pose."),
    max_depth_spread: float = typer.Option(0.02, help="Drop a render keypoint whose 5 x 5 rendered depths span "
                                           "more than this share (max/min - 1): on a silhouette the depth is "
                                           "a blend of two surfaces. 0 keeps them."),
    viz: Optional[Path] = typer.Option(None, "--viz", help="Write per query: matches coloured by reprojection "
                                                           "error, and query | input-pose render | refined render."),
    fallback: Optional[Path] = typer.Option(None, "--fallback", help="A second poses.h5 (e.g. the first PnP's, "
                                            "when POSES are the guided ones): a query none of whose iterations is "
                                            "accepted, or with no pose, is refined from its pose there."),
    max_image_pixels: int = MaxPixelsOpt,
    overwrite: bool = OverwriteOpt, json_out: bool = JsonOpt, quiet: bool = QuietOpt, debug: bool = DebugOpt,
):
    """GS-CPR: render the 3DGS at each pose, match the query to the render, lift with depth, PnP again."""
    from stages import pnp, refine

    from .console import err, kv_table, print_json, progress_bar

    cfg = refine.RefineConfig(iterations=iterations, matcher=matcher, matcher_weights=matcher_weights,
                              sift_contrast=sift_contrast, max_error=max_error, min_inliers=min_inliers,
                              max_depth_spread=max_depth_spread, max_image_pixels=max_image_pixels)
    with progress_bar("refining poses", enabled=not quiet) as update:
        path = refine.run(cfg, poses, scene, images, output, queries, poses_txt, overwrite=overwrite, progress=update,
                          viz_dir=viz, fallback=fallback)
    s = pnp.summary(path)
    if not quiet:
        err.print(kv_table(f"refined poses {path}", {"queries": s["num_queries"], "with a pose": s["num_localized"],
                                                     "hloc poses": str(poses_txt or path.with_suffix('.txt'))}))
    if json_out:
        print_json(s)
