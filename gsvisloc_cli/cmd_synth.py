"""``gsvisloc synth``."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .app import DebugOpt, JsonOpt, OverwriteOpt, QuietOpt, app, guarded


@app.command("synth")
@guarded("synth")
def synth_cmd(
    out_dir: Path = typer.Argument(..., metavar="OUT_DIR", help="Folder to write the scene, views and models to."),
    kind: str = typer.Option("room", "--kind", help="room (furnished box room, walk-through) or object "
                                                    "(textured object on a ground disk, orbit)."),
    seed: int = typer.Option(0, "--seed", help="Seed: the same seed gives the same scene, poses and images."),
    gaussians: Optional[int] = typer.Option(None, "--gaussians", help="Gaussian budget (default 200000; "
                                                                      "--tiny: 4000)."),
    views: Optional[int] = typer.Option(None, "--views", help="Number of train views (default 60; --tiny: 4)."),
    test_views: Optional[int] = typer.Option(None, "--test-views", help="Number of test views, on a different "
                                                                        "path (default 20; --tiny: 2)."),
    sh_degree: int = typer.Option(3, "--sh-degree", help="SH degree of the Gaussians (1-3)."),
    tiny: bool = typer.Option(False, "--tiny", help="A few thousand Gaussians, 160x120 views (f = 131.25), "
                                                    "4 train + 2 test views: for tests (< 5 s)."),
    overwrite: bool = OverwriteOpt, json_out: bool = JsonOpt, quiet: bool = QuietOpt, debug: bool = DebugOpt,
):
    """Make a deterministic synthetic posed 3DGS scene: scene.ply, rendered train/test views with depth,
    COLMAP models (sparse/0, sparse_test/0), hloc ground truth and query lists, synth.json."""
    from stages import synth

    from .console import err, print_json, progress_bar

    overrides = {"kind": kind, "seed": seed, "sh_degree": sh_degree}
    for key, value in (("num_gaussians", gaussians), ("num_train", views), ("num_test", test_views)):
        if value is not None:
            overrides[key] = value
    cfg = synth.preset("tiny" if tiny else "default", **overrides)
    with progress_bar("rendering views", enabled=not quiet) as update:
        synth.run(cfg, out_dir, overwrite=overwrite, progress=update)
    s = synth.summary(out_dir)
    if not quiet:
        c, st = s["counts"], s["stats"]
        err.print(f"{out_dir}: {s['kind']} seed {s['seed']}: {c['gaussians']:,} Gaussians "
                  f"({100 * st['opaque_fraction']:.1f} % opacity >= 0.9, {c['floaters']:,} floaters, SH degree "
                  f"{st['sh_degree']}), {c['train_views']} train + {c['test_views']} test views ({s['camera']}), "
                  f"{s['models']['train']['num_points3D']:,} points3D in sparse/0, {s['seconds']['total']:.1f} s")
    if json_out:
        print_json(s)
