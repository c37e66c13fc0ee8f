"""``gsvisloc encode-scene`` and ``gsvisloc match``."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .app import (DebugOpt, DeviceOpt, JsonOpt, MaxPixelsOpt, OverwriteOpt, QuietOpt, SceneSamplesOpt,
                  ThresholdOpt, app, guarded, parse_image_size, query_set)
from .weights import resolve_model

ModelOpt = typer.Option(None, "--model", "-m", help="Model checkpoint: NAME.safetensors with NAME.json beside it "
                                                    "(default: the shipped model).")


@app.command("encode-scene")
@guarded("encode-scene")
def encode_scene_cmd(
    scene: Path = typer.Argument(..., metavar="SCENE", help="scene.h5 written by prep-gs; with --map render the 3DGS "
                                 "(.ply, .splat, INRIA folder) or a scene folder whose cameras are rendered."),
    model: Optional[Path] = ModelOpt,
    output: Path = typer.Option(..., "--output", "-o", help="The scene_feats.h5 (or render_map.h5) to write."),
    map_kind: str = typer.Option("network", "--map", help="network: encode the Gaussians with the model; render: "
                                 "no model, a map of SIFT features of 3DGS renders lifted with their depth."),
    map_views: str = typer.Option("auto", "--map-views", help="--map render: auto (SCENE's cameras when it is a "
                                  "scene folder with sparse/0, transforms.json, cameras.json or synth.json; else "
                                  "sampled), orbit (about an object), inside (in a room's free space), or a scene "
                                  "folder whose training cameras are rendered."),
    map_num_views: int = typer.Option(150, "--map-num-views", min=1, help="--map render: views sampled for orbit "
                                      "and inside."),
    map_extra_views: int = typer.Option(300, "--map-extra-views", min=0, help="--map render: sampled views added "
                                        "to the cameras' (views where no photo was taken)."),
    seed: int = typer.Option(0, help="Seed of the (first) subsample to the model's number of Gaussians."),
    samples: int = typer.Option(2, "--samples", min=1, help="Subsamples encoded (seeds SEED, SEED+1, ...); match "
                                "pools its matches over them (1 when the scene has no more Gaussians than the model "
                                "takes)."),
    device: str = DeviceOpt, overwrite: bool = OverwriteOpt, json_out: bool = JsonOpt, quiet: bool = QuietOpt,
    debug: bool = DebugOpt,
):
    """Encode the Gaussians once with the KPConv scene encoder (query-independent, cached), or (--map render)
    build the training-free map from renders."""
    from stages import encode_scene

    from .console import err, kv_table, print_json

    if map_kind == "render":
        _render_map(scene, output, map_views, map_num_views, map_extra_views, seed, model, overwrite, json_out, quiet)
        return
    if map_kind != "network":
        from stages.errors import InputError

        raise InputError(f"--map {map_kind!r}: expected network or render")

    existed = output.exists()
    path = encode_scene.run(encode_scene.EncodeConfig(seed=seed, samples=samples, device=device), scene,
                            resolve_model(model), output, overwrite=overwrite)
    s = encode_scene.summary(path)
    s["skipped"] = existed and not overwrite
    if not quiet:
        err.print(kv_table(f"scene features {path}", {
            "scene_id": s["scene_id"][:16] + "…", "model_id": s["model_id"][:16] + "…",
            "Gaussians encoded": f"{s['num_gaussians_used']:,}", "samples": s["samples"],
            "points (N_g)": " + ".join(f"{n:,}" for n in s["sample_sizes"]),
            "feature dim": s["feature_dim"], "voxel sizes (first sample)": ", ".join(f"{v:.4g}" for v in s["voxels"]),
            "skipped (up to date)": s["skipped"], "notes": s["notes"]}))
    if json_out:
        print_json(s)


def _render_map(scene: Path, output: Path, views: str, num_views: int, extra_views: int, seed: int, model,
                overwrite: bool, json_out: bool, quiet: bool) -> None:
    from stages import render_map
    from stages.errors import InputError

    from .console import err, kv_table, print_json, progress_bar

    if model is not None:
        raise InputError("--map render uses no model: leave out --model")
    views, cameras = render_map.parse_views(views)
    cfg = render_map.RenderMapConfig(views=views, num_views=num_views, extra_views=extra_views, seed=seed)
    existed = output.exists()
    with progress_bar("rendering the map", enabled=not quiet) as update:
        path = render_map.build(cfg, scene, output, cameras=cameras, overwrite=overwrite, progress=update)
    s = render_map.summary(path)
    s["skipped"] = existed and not overwrite
    if not quiet:
        err.print(kv_table(f"render map {path}", {
            "scene_id": s["scene_id"][:16] + "…", "views": f"{s['num_views']} ({s['views_source']})",
            "3D points": f"{s['num_points']:,}", "median points per view": f"{s['median_points_per_view']:.0f}",
            "seconds": s["seconds"], "skipped (up to date)": s["skipped"]}))
    if json_out:
        print_json(s)


@app.command("match")
@guarded("match")
def match_cmd(
    scene: Path = typer.Option(..., "--scene", help="scene_feats.h5, scene.h5, a render_map.h5 (encode-scene --map "
                                                    "render: no model), or a 3DGS .ply/.splat/INRIA folder (earlier "
                                                    "stages then run, cached beside the output)."),
    query: Optional[Path] = typer.Option(None, "--query", help="One query image."),
    camera: Optional[str] = typer.Option(None, "--camera", help="Its camera, 'MODEL W H params...' (else EXIF "
                                                                "focal length, else a 60 degree field of view)."),
    queries: Optional[Path] = typer.Option(None, "--queries", help="hloc query list: 'name MODEL W H params...'."),
    images: Optional[Path] = typer.Option(None, "--images", help="Folder the query names are relative to."),
    model: Optional[Path] = ModelOpt,
    output: Path = typer.Option(..., "--output", "-o", help="The matches.h5 to write (resumable)."),
    threshold: Optional[float] = ThresholdOpt,
    fine_readout: Optional[str] = typer.Option(None, "--fine-readout", help="A fine match's position: mean (the "
                                               "heatmap's expectation) or peak (near its maximum); default: the "
                                               "model's."),
    image_size: Optional[str] = typer.Option(None, help="Network input WxH (default: the model's, e.g. 480x480)."),
    shard: Optional[str] = typer.Option(None, help="K/N: only every N-th query by sorted name, from K (0-based)."),
    prior: Optional[Path] = typer.Option(None, "--prior", help="poses.h5 of these queries (from pnp): guided "
                                         "matching, each point the 3DGS shows at a query's prior pose placed by the "
                                         "fine level in the cell the pose projects it to (queries the prior did not "
                                         "localize are matched as usual)."),
    prior_scene: Optional[Path] = typer.Option(None, "--prior-scene", help="The 3DGS (.ply, .splat, INRIA folder) "
                                               "for --prior's depth renders, when --scene is an HDF5 file."),
    scene_samples: int = SceneSamplesOpt,
    max_image_pixels: int = MaxPixelsOpt,
    device: str = DeviceOpt, overwrite: bool = OverwriteOpt, json_out: bool = JsonOpt, quiet: bool = QuietOpt,
    debug: bool = DebugOpt,
):
    """Match query images against the scene: 3D-2D correspondences in original-image pixels."""
    import h5py

    from stages import match

    from .console import err, kv_table, print_json, progress_bar

    qdict, folder = query_set(query, queries, images, camera, max_image_pixels, quiet)
    from stages import render_map

    if render_map.is_render_map(scene):
        if model is not None or prior is not None:
            from stages.errors import InputError

            raise InputError("a render map is matched with SIFT: --model and --prior do not apply", scene)
        with progress_bar("matching queries", enabled=not quiet) as update:
            path = render_map.match_run(render_map.RenderMatchConfig(max_image_pixels=max_image_pixels), scene,
                                        qdict, folder, output, overwrite=overwrite, shard=match.parse_shard(shard),
                                        progress=update)
        s = match.summary(path)
        if not quiet:
            err.print(kv_table(f"matches {path}", {
                "queries": s["num_queries"], "median matches per query": f"{s['median_matches']:.0f}",
                "scene_id": s["scene_id"][:16] + "…", "map": "render map (SIFT)"}))
        if json_out:
            print_json(s)
        return
    w, h = parse_image_size(image_size)
    cfg = match.MatchConfig(threshold=threshold, image_width=w, image_height=h, device=device,
                            max_image_pixels=max_image_pixels, fine_readout=fine_readout)
    if prior is not None and prior_scene is None and not (scene.is_file() and h5py.is_hdf5(scene)):
        prior_scene = scene
    with progress_bar("matching queries", enabled=not quiet) as update:
        path = match.run(cfg, scene, qdict, folder, resolve_model(model), output, overwrite=overwrite,
                         shard=match.parse_shard(shard), progress=update, scene_samples=scene_samples,
                         prior=prior, prior_scene=prior_scene)
    s = match.summary(path)
    if not quiet:
        err.print(kv_table(f"matches {path}", {
            "queries": s["num_queries"], "median matches per query": f"{s['median_matches']:.0f}",
            "scene_id": s["scene_id"][:16] + "…", "model_id": s["model_id"][:16] + "…"}))
    if json_out:
        print_json(s)
