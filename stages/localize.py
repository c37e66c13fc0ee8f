"""``localize``: prep-gs -> encode-scene -> match -> pnp -> refine in one call, every artifact cached in
OUT_DIR so that a rerun (or a killed run) continues where it stopped:

  OUT_DIR/scene.h5, scene_feats.h5, matches.h5, poses.h5 (+ poses_pnp.txt), matches_guided.h5,
  poses_guided.h5 (+ poses_guided.txt), refined.h5, poses.txt

``guided`` (the default): the PnP poses are the prior of a second, guided match (:mod:`stages.match`:
the network's fine level places every point the 3DGS shows at the prior in the cell the prior projects it to), PnP
is solved again on those matches, and refinement starts from these poses (from the first PnP's where none of its
iterations is accepted: :mod:`stages.refine`'s fallback). poses_pnp.txt stays the poses of the first PnP, so that
both can be scored.

A second hypothesis for the views refinement cannot verify (none of its iterations found ``min_inliers`` SIFT
inliers against the render at the pose: the pose is wrong, or the view shows too little): with ``retry_samples``,
those queries are matched again against a scene encoded as that many subsamples (scene_feats_retry.h5, whose first
samples are scene_feats.h5's, taken as they are; matches_retry.h5), solved (poses_retry.h5) and refined
(refined_retry.h5); a query whose retry refinement is accepted takes that result in refined.h5 (attribute
``retry``). A view still unverified keeps its pose with the reason, which ``localize`` prints (EXPERIMENTS.md,
"H-RT").

Nothing is computed twice in one call: the guided match takes each query's alignment against the scene samples
from the first match (:class:`stages.match.AlignCache`), the retry its samples from the first encoding and
the matches of those samples (and the query's image encoding) from the first match, refinement the query's SIFT
features from its first start (:data:`stages.matchers.sift.QUERY_FEATURES`), every stage the 3DGS that the one
before it read (:func:`stages.gaussians.load_gaussians_shared`), and refinement does not repeat an iteration that
left the pose where it was. ``timing.json`` records the call's wall time:
the scene's one-off preparation (prep-gs, encode-scene, the render map) and the rest per query (EXPERIMENTS.md,
"H-S2").

With ``map = "render"`` no network is used: the matches are made against the training-free render map
(:mod:`stages.render_map`, built once into OUT_DIR/render_map.h5 from the scene folder's cameras or sampled views),
then PnP with its visibility passes, a guided match around the first PnP's poses (each query keypoint matched
among the map points the 3DGS shows there that project near it) and PnP again, and refinement as above (no retry:
it re-encodes the scene for the network).

With ``shard = (K, N)`` the per-query artifacts get a ``.K-of-N`` suffix; ``merge`` joins the shards.
With ``oracle_gt`` (ground-truth poses) the matches are made from the ground truth instead of the network
(:mod:`stages.oracle`): no model is needed, which checks the rest of the chain, and its resume, for real.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .errors import InputError
from .images import DEFAULT_MAX_PIXELS


MAPS = ("network", "render")


@dataclass(frozen=True)
class LocalizeConfig:
    refine_iterations: int = 3   # 0: no refinement
    pnp_max_error: float | None = None  # None: pnp's auto threshold
    visibility_passes: int = 2  # pnp's re-solves on the matches the scene shows at the pose (0: off)
    refine_max_error: float = 4.0
    threshold: float | None = None
    image_width: int | None = None   # network input (None: the model's)
    image_height: int | None = None
    device: str = "auto"
    max_image_pixels: int = DEFAULT_MAX_PIXELS
    fine_readout: str | None = None  # None: the model's
    scene_samples: int | None = None  # subsamples of the scene encoded and matched (None: encode-scene's default)
    guided: bool = True  # a guided match and PnP around the first PnP poses
    retry_samples: int = 4  # scene subsamples of the second hypothesis for unverified views (0: no retry; H-RT, H-S2)
    map: str = "network"  # network (a trained model's matches) | render (the training-free render map, no model)
    map_views: str = "auto"  # render map: auto | orbit | inside | a scene folder whose cameras are rendered
    map_extra_views: int = 300  # render map: sampled views added to the cameras'

    def __post_init__(self):
        if self.map not in MAPS:
            raise InputError(f"--map {self.map!r}: expected one of {', '.join(MAPS)}")


def run(cfg: LocalizeConfig, scene: str | Path, queries: dict, images: str | Path, model: str | Path | None,
        out_dir: str | Path, shard: tuple[int, int] | None = None, overwrite: bool = False,
        progress: Callable[[str, int, int], None] | None = None, viz_dir: str | Path | None = None,
        oracle_gt: dict | None = None) -> dict[str, Path]:
    import time

    from . import match, pnp, refine
    from .gaussians import clear_shared, resolve_scene_path
    from .matchers.sift import QUERY_FEATURES

    t_start, prep = time.perf_counter(), []  # prep: seconds of the one-off scene preparation
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sfx = "" if shard is None else f".{shard[0]}-of-{shard[1]}"
    step = (lambda name: (lambda d, n: progress(name, d, n))) if progress else (lambda name: None)
    if oracle_gt is not None:
        src = resolve_scene_path(scene)
        p = _oracle_matches(src, queries, oracle_gt, out, sfx, shard, overwrite)
    elif cfg.map == "render":
        p = _render_map_matches(cfg, scene, queries, images, out, sfx, shard, overwrite, step, prep)
        src = p.pop("scene_ply")
    elif model is None:
        raise InputError("localize needs --model CKPT, --map render (no model), or --oracle-matches with --gt")
    else:
        src = resolve_scene_path(scene)
        p = _network_matches(cfg, src, queries, images, model, out, sfx, shard, overwrite, step("matching"), prep)
    pnp_cfg = _pnp_config(cfg)
    p["poses"] = pnp.run(pnp_cfg, p["matches"], out / f"poses{sfx}.h5", out / f"poses_pnp{sfx}.txt",
                         overwrite=overwrite, progress=step("pnp"), scene=src)
    start = p["poses"]
    if cfg.guided and oracle_gt is None:
        if cfg.map == "render":
            from . import render_map

            p["matches_guided"] = render_map.match_run(
                _render_match_config(cfg), p["render_map"], queries, images, out / f"matches_guided{sfx}.h5",
                overwrite=overwrite, shard=shard, progress=step("guided matching"), prior=p["poses"],
                prior_scene=src)
        else:
            p["matches_guided"] = match.run(_match_config(cfg), p["scene_features"], queries, images, model,
                                            out / f"matches_guided{sfx}.h5", overwrite=overwrite, shard=shard,
                                            progress=step("guided matching"), prior=p["poses"], prior_scene=src)
        p["poses_guided"] = start = pnp.run(pnp_cfg, p["matches_guided"],
                                            out / f"poses_guided{sfx}.h5", out / f"poses_guided{sfx}.txt",
                                            overwrite=overwrite, progress=step("guided pnp"), scene=src)
    final = out / f"poses{sfx}.txt"
    if cfg.refine_iterations > 0:
        p["refined"] = refine.run(_refine_config(cfg), start, src, images,
                                  out / f"refined{sfx}.h5", poses_txt=final, overwrite=overwrite,
                                  progress=step("refining"), viz_dir=viz_dir,
                                  fallback=None if start == p["poses"] else p["poses"])
    else:
        pnp.write_poses_txt(start, final)
    if cfg.refine_iterations > 0 and cfg.retry_samples > 0 and oracle_gt is None and cfg.map == "network":
        _retry(cfg, p, src, queries, images, model, out, sfx, overwrite, step("retrying"), prep)
    match.ALIGNED.clear()  # kept for this call's guided match and retry only
    QUERY_FEATURES.clear()  # and the queries' SIFT features, for refine's second start and the retry
    clear_shared()  # and the 3DGS that its stages render
    p["poses_txt"] = final
    p["timing"] = _write_timing(out / f"timing{sfx}.json", len(match.select_shard(list(queries), shard)),
                                time.perf_counter() - t_start, sum(prep))
    return p


def _write_timing(path: Path, n: int, total: float, prep: float) -> Path:
    """This call's wall time: the scene's one-off preparation and the rest per query (stages that were cached cost
    nothing: a rerun reports its own work)."""
    import json

    from .artifacts import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps({"queries": n, "total_s": round(total, 3), "preparation_s": round(prep, 3),
                                   "per_query_s": round((total - prep) / max(n, 1), 3)}, indent=2) + "\n")
    return path


def read_timing(path: str | Path) -> dict:
    import json

    return json.loads(Path(path).read_text())


def _pnp_config(cfg: LocalizeConfig):
    from .pnp import PnPConfig

    return PnPConfig(max_error=cfg.pnp_max_error, visibility_passes=cfg.visibility_passes)


def _refine_config(cfg: LocalizeConfig):
    from .refine import RefineConfig

    return RefineConfig(iterations=cfg.refine_iterations, max_error=cfg.refine_max_error,
                        max_image_pixels=cfg.max_image_pixels)


def verified(r: dict) -> bool:
    """Whether a refined query's pose was confirmed by its render (an accepted refinement iteration)."""
    return r["success"] and not r["reason"]


def _retry(cfg: LocalizeConfig, p: dict, src: Path, queries: dict, images, model, out: Path, sfx: str,
           overwrite: bool, progress, prep: list) -> None:
    """The second hypothesis for unverified queries (module docstring); updates refined.h5 and poses.txt."""
    import time

    from . import encode_scene, match, pnp, refine

    done = pnp.read_results(p["refined"])
    # the views refine left unverified: those a retry already replaced are still among them, so that a rerun asks
    # for the same queries as the cached retry artifacts hold
    todo = {n: queries[n] for n, r in done.items() if not verified(r) or r["retry"]}
    if not todo:
        return
    enc = encode_scene.EncodeConfig(device=cfg.device, samples=cfg.retry_samples)
    t = time.perf_counter()
    feats = encode_scene.run(enc, p["scene"], model, out / "scene_feats_retry.h5", overwrite=overwrite,
                             reuse=p["scene_features"])  # its first samples are the first pass's
    prep.append(time.perf_counter() - t)
    m = match.run(_match_config(cfg), feats, todo, images, model, out / f"matches_retry{sfx}.h5",
                  overwrite=overwrite, progress=progress)
    poses = pnp.run(_pnp_config(cfg), m, out / f"poses_retry{sfx}.h5", out / f"poses_retry{sfx}.txt", overwrite=overwrite,
                    scene=src)
    ref = refine.run(_refine_config(cfg), poses, src, images,
                     out / f"refined_retry{sfx}.h5", poses_txt=out / f"refined_retry{sfx}.txt", overwrite=overwrite)
    better = [n for n, r in pnp.read_results(ref).items() if verified(r) and not done[n]["retry"]]
    p.update(scene_features_retry=feats, matches_retry=m, poses_retry=poses, refined_retry=ref)
    if better:  # else refine's poses.txt stands
        replace_queries(p["refined"], ref, better, {"retry": f"scene samples {cfg.retry_samples}"})
        pnp.write_poses_txt(p["refined"], out / f"poses{sfx}.txt")


def replace_queries(target: Path, source: Path, names: list[str], attrs: dict) -> None:
    """Replace the groups ``names`` of the HDF5 ``target`` by ``source``'s (same format), with ``attrs`` added;
    atomic."""
    import shutil

    import h5py

    from .artifacts import atomic_path

    with atomic_path(Path(target)) as tmp:
        shutil.copyfile(target, tmp)
        with h5py.File(tmp, "a") as dst, h5py.File(source, "r") as srcf:
            for n in names:
                if n in dst:
                    del dst[n]
                srcf.copy(srcf[n], dst, name=n)
                dst[n].attrs.update(attrs)


def _network_matches(cfg: LocalizeConfig, src: Path, queries: dict, images: str | Path, model: str | Path,
                     out: Path, sfx: str, shard, overwrite: bool, progress, prep: list) -> dict[str, Path]:
    """prep-gs (with the model's opacity filter), encode-scene (their seconds appended to ``prep``) and match."""
    import time

    from . import encode_scene, match, prep_gs
    from .nets.weights import read_model_json

    t = time.perf_counter()
    mcfg = read_model_json(model)
    p = {"scene": prep_gs.run(prep_gs.PrepConfig(min_opacity=mcfg.get("min_opacity", 0.9)), src, out / "scene.h5",
                              overwrite=overwrite)}
    enc = encode_scene.EncodeConfig(device=cfg.device, samples=cfg.scene_samples or encode_scene.EncodeConfig.samples)
    p["scene_features"] = encode_scene.run(enc, p["scene"], model, out / "scene_feats.h5", overwrite=overwrite)
    prep.append(time.perf_counter() - t)
    p["matches"] = match.run(_match_config(cfg), p["scene_features"], queries, images, model,
                             out / f"matches{sfx}.h5", overwrite=overwrite, shard=shard, progress=progress)
    return p


def _render_map_matches(cfg: LocalizeConfig, scene, queries: dict, images, out: Path, sfx: str, shard,
                        overwrite: bool, step, prep: list) -> dict[str, Path]:
    """The render map (built once into OUT/render_map.h5; its seconds appended to ``prep``) and the queries'
    matches against it."""
    import time

    from . import render_map

    t = time.perf_counter()

    views, cameras = render_map.parse_views(cfg.map_views)
    mcfg = render_map.RenderMapConfig(views=views, extra_views=cfg.map_extra_views)
    src, _ = render_map.scene_source(scene, cameras, views)
    p = {"scene_ply": src}
    p["render_map"] = render_map.build(mcfg, scene, out / "render_map.h5", cameras=cameras, overwrite=overwrite,
                                       progress=step("rendering the map"))
    prep.append(time.perf_counter() - t)
    p["matches"] = render_map.match_run(_render_match_config(cfg), p["render_map"], queries, images,
                                        out / f"matches{sfx}.h5", overwrite=overwrite, shard=shard,
                                        progress=step("matching"))
    return p


def _render_match_config(cfg: LocalizeConfig):
    from .render_map import RenderMatchConfig

    return RenderMatchConfig(max_image_pixels=cfg.max_image_pixels)


def _match_config(cfg: LocalizeConfig):
    from .match import MatchConfig

    return MatchConfig(threshold=cfg.threshold, image_width=cfg.image_width, image_height=cfg.image_height,
                       device=cfg.device, max_image_pixels=cfg.max_image_pixels, fine_readout=cfg.fine_readout)


def _oracle_matches(src: Path, queries: dict, gt: dict, out: Path, sfx: str, shard, overwrite: bool,
                    ) -> dict[str, Path]:
    """prep-gs (default filter) and matches made from the ground-truth poses (labelled as oracle)."""
    from . import prep_gs
    from .match import select_shard
    from .oracle import oracle_matches

    names = select_shard(list(queries), shard)
    missing = [n for n in names if n not in gt]
    if missing:
        raise InputError(f"--oracle-matches: no ground-truth pose for query {missing[0]!r} "
                         f"({len(missing)} of {len(names)} missing)")
    p = {"scene": prep_gs.run(prep_gs.PrepConfig(), src, out / "scene.h5", overwrite=overwrite)}
    p["matches"] = oracle_matches(p["scene"], {n: queries[n] for n in names}, gt, out / f"matches{sfx}.h5",
                                  overwrite=overwrite)
    return p


def merge(inputs: list[str | Path], output: str | Path) -> Path:
    """Join sharded poses/refined (or matches) files of one scene into one; the formats and scene_ids must agree."""
    import shutil

    import h5py

    from .artifacts import atomic_path, open_h5, query_names

    inputs = [Path(x) for x in inputs]
    if not inputs:
        raise InputError("merge needs at least one input file")
    with h5py.File(inputs[0], "r") as f:
        fmt = str(f.attrs.get("format", ""))
    if fmt not in ("matches", "poses"):
        raise InputError(f"is a {fmt or 'non-gsvisloc'} file; merge joins matches or poses files", inputs[0])
    with open_h5(inputs[0], fmt) as f:
        scene_id = str(f.attrs["scene_id"])
    seen: dict[str, Path] = {}
    output = Path(output)
    with atomic_path(output) as tmp:
        shutil.copyfile(inputs[0], tmp)
        with h5py.File(tmp, "a") as dst:
            for n in query_names(dst):
                seen[n] = inputs[0]
            for src in inputs[1:]:
                with open_h5(src, fmt, scene_id=scene_id) as f:
                    for n in query_names(f):
                        if n in seen:
                            raise InputError(f"query {n!r} is in both {seen[n]} and this file", src)
                        f.copy(f[n], dst, name=n)
                        seen[n] = src
    if fmt == "poses":
        from .pnp import write_poses_txt

        write_poses_txt(output, output.with_suffix(".txt"))
    return output
