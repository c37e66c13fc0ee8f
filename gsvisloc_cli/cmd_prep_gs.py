"""``gsvisloc prep-gs``."""
from __future__ import annotations

from pathlib import Path

import typer

from .app import DebugOpt, JsonOpt, OverwriteOpt, QuietOpt, app, guarded


@app.command("prep-gs")
@guarded("prep-gs")
def prep_gs_cmd(
    scene: Path = typer.Argument(..., metavar="SCENE", help="INRIA 3DGS .ply, a .splat file, or an INRIA output folder "
                                           "(point_cloud/iteration_*/point_cloud.ply, latest iteration)."),
    output: Path = typer.Option(..., "--output", "-o", help="The scene.h5 to write."),
    min_opacity: float = typer.Option(0.9, help="Keep Gaussians whose activated opacity is at least this."),
    max_gaussians: int = typer.Option(100_000, help="Seeded uniform subsample to at most this many (0: no cap)."),
    seed: int = typer.Option(0, help="Seed of the subsample."),
    overwrite: bool = OverwriteOpt, json_out: bool = JsonOpt, quiet: bool = QuietOpt, debug: bool = DebugOpt,
):
    """Check, filter and subsample a 3DGS scene into scene.h5 (activated parameters, SH, source indices)."""
    from stages import prep_gs

    from .console import err, print_json, progress_bar, scene_table

    cfg = prep_gs.PrepConfig(min_opacity=min_opacity, max_gaussians=max_gaussians, seed=seed)
    existed = output.exists()
    with progress_bar("reading Gaussians", enabled=not quiet) as update:
        path = prep_gs.run(cfg, scene, output, overwrite=overwrite, progress=update)
    s = prep_gs.summary(path)
    s["skipped"] = existed and not overwrite
    if not quiet:
        if s["skipped"]:
            err.print(f"{output} is up to date (same input and settings): skipped; --overwrite to redo")
        err.print(scene_table(s))
    if json_out:
        print_json(s)
