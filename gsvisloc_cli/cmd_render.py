"""``gsvisloc render``: one view (--camera --pose -o) or many (--poses --queries --out-dir)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .app import DebugOpt, JsonOpt, OverwriteOpt, QuietOpt, app, guarded

DEVICES = {"auto": "auto", "cpu": "cpu", "cuda": "gsplat"}


@app.command("render")
@guarded("render")
def render_cmd(
    scene: Path = typer.Option(..., "--scene", "-s", help="INRIA 3DGS .ply, .splat, INRIA output folder or scene.h5."),
    camera: Optional[str] = typer.Option(None, help="COLMAP camera 'MODEL W H params...', e.g. "
                                         "'PINHOLE 640 480 525 525 320 240' (batch: the camera of every view)."),
    pose: Optional[str] = typer.Option(None, help="One view's cam_from_world 'qw qx qy qz tx ty tz'."),
    output: Optional[Path] = typer.Option(None, "--output", "-o", help="One view's image (.png, .jpg)."),
    depth: Optional[Path] = typer.Option(None, help="One view's expected depth, float32 .npy (0 = empty)."),
    poses: Optional[Path] = typer.Option(None, help="Many views: hloc poses file 'name qw qx qy qz tx ty tz'."),
    queries: Optional[Path] = typer.Option(None, help="Many views: hloc 'name MODEL W H params...' cameras."),
    out_dir: Optional[Path] = typer.Option(None, help="Many views: write OUT_DIR/name (extension -> .png)."),
    depth_dir: Optional[Path] = typer.Option(None, help="Many views: also write DEPTH_DIR/name (extension -> .npy)."),
    background: str = typer.Option("0,0,0", help="Background colour 'R,G,B' in [0, 1]."),
    device: str = typer.Option("auto", help="auto (gsplat when CUDA and gsplat are there), cpu or cuda."),
    shard: Optional[str] = typer.Option(None, help="Many views: render only shard K/N (every N-th by name)."),
    overwrite: bool = OverwriteOpt, json_out: bool = JsonOpt, quiet: bool = QuietOpt, debug: bool = DebugOpt,
):
    """Render posed views of a 3DGS scene (INRIA rasterizer semantics, CPU or gsplat on CUDA)."""
    from stages.errors import InputError
    from stages.geometry import parse_camera, read_poses, read_queries
    from stages.raster import views as rv

    from .console import err, print_json, progress_bar

    if device not in DEVICES:
        raise InputError(f"--device {device!r}: choose auto, cpu or cuda")
    if device == "cuda":
        from stages.raster import _cuda_gsplat

        if not _cuda_gsplat():
            raise InputError("--device cuda: CUDA or the gsplat package is not available (pip install gsplat)")
    cfg = rv.RenderConfig(background=rv.parse_background(background), backend=DEVICES[device])
    single = {"--pose": pose, "-o/--output": output, "--depth": depth}
    batch = {"--poses": poses, "--queries": queries, "--out-dir": out_dir, "--depth-dir": depth_dir, "--shard": shard}
    if not scene.exists():
        raise InputError("no such scene file or folder", scene)
    if poses is None:
        used = [k for k, v in batch.items() if v is not None]
        if used or pose is None or output is None or camera is None:
            raise InputError("give --camera, --pose and -o for one view, or --poses, --queries (or --camera) and "
                             "--out-dir for many" + (f" (got {', '.join(used)} without --poses)" if used else ""))
        cam = parse_camera(camera)
        rigid = rv.parse_pose(pose)
        for path in (output, depth):
            if path is not None and path.exists() and not overwrite:
                raise InputError("exists; pass --overwrite to replace it", path)
        g = rv.load_scene_gaussians(scene)
        s = rv.render_to_files(cfg, g, cam, rigid, output, depth)
        s.update(scene=str(scene), num_gaussians=len(g))
        if not quiet:
            cov = f"{100 * s['coverage']:.1f}% of pixels covered"
            err.print(f"rendered {output} ({len(g):,} Gaussians, {s['seconds']:.2f} s, {cov})")
            for note in s["notes"]:
                err.print(f"note: {note}")
    else:
        used = [k for k, v in single.items() if v is not None]
        if used:
            raise InputError(f"{', '.join(used)} belong to one view; with --poses use --out-dir and --depth-dir")
        if out_dir is None or (queries is None) == (camera is None):
            raise InputError("with --poses give --out-dir and exactly one of --queries or --camera")
        rigids = read_poses(poses)
        if queries is not None:
            cams = read_queries(queries)
            missing = [n for n in rigids if n not in cams]
            if missing:
                raise InputError(f"{len(missing)} pose name(s) have no camera in {queries}, "
                                 f"first {missing[0]!r}", poses)
        else:
            one = parse_camera(camera)
            cams = {n: one for n in rigids}
        jobs = {n: (cams[n], r) for n, r in rigids.items()}
        with progress_bar("rendering views", enabled=not quiet) as update:
            s = rv.run_views(cfg, scene, jobs, out_dir, depth_dir, overwrite=overwrite, shard=rv.parse_shard(shard),
                             progress=update)
        if not quiet:
            err.print(f"{s['num_rendered']} view(s) rendered to {out_dir}, {s['num_skipped']} skipped (present; "
                      "--overwrite to redo)")
            notes = sorted({n for v in s["views"].values() for n in v.get("notes", [])})
            for note in notes:
                err.print(f"note: {note}")
    if json_out:
        print_json(s)
