"""Stage ``refine`` (GS-CPR, paper 3.4): render the 3DGS at the current pose, match the query to the render,
lift the render's keypoints with the rendered depth, and solve PnP + RANSAC again; ``iterations`` times.

Render keypoints on a depth edge are left out (``max_depth_spread``; all are used again when PnP fails
without them). An iteration whose PnP has fewer than ``min_inliers`` inliers keeps the previous pose. Each
iteration is recorded per query: ``iter_cam_from_world (I, 3, 4)``, ``iter_num_matches``, ``iter_num_inliers``,
``iter_accepted``. An iteration after one that was not accepted would render, match and solve at the same pose,
exactly as it did: it is recorded as its copy, not run. Input poses come from poses.h5 (cameras included) or any
hloc poses.txt with a query list, so the poses of other localizers can be refined too.

A refined pose is verified when its last iteration was accepted; when the iteration after the last accepted one
was rejected, the render at the pose that iteration reached refuted it, and the query is unverified with that reason
(:func:`confirmed`; EXPERIMENTS.md, H-RV). A second start (``fallback``, another poses.h5 of the same queries:
``localize`` gives the first PnP's poses when refinement starts from the guided ones): a query not verified from its
pose is refined again from the fallback's pose, when it has a different one, and the result of that start is kept
if it is verified; a query with no pose starts from the fallback's (the query's attribute ``start`` says
which: "poses" or "fallback"). A gross PnP failure sits at the edge of refinement's basin, where the render's SIFT
inliers are about ``min_inliers`` (EXPERIMENTS.md, H-GM).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import InputError
from .images import DEFAULT_MAX_PIXELS
from .matchers.sift import CONTRAST as SIFT_CONTRAST
from .pnp import PnPConfig, PoseResult, solve


@dataclass(frozen=True)
class RefineConfig:
    iterations: int = 3
    matcher: str = "sift"
    matcher_weights: str | None = None  # loftr: a local .safetensors file (recorded by sha256 in the inputs)
    sift_contrast: float = SIFT_CONTRAST  # sift: OpenCV's contrastThreshold (its own 0.04 left plain walls unrefined)
    max_error: float = 4.0        # PnP threshold in original-image pixels
    min_inliers: int = 12        # 20 before: it threw away correct poses of 15-19 SIFT matches on plain walls
    min_alpha: float = 0.5        # render pixels less opaque than this have no reliable depth
    max_depth_spread: float = 0.02  # drop a render keypoint whose 5 x 5 depths span more than this share (0: off)
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seed: int = 0
    max_image_pixels: int = DEFAULT_MAX_PIXELS  # larger query images are refused (0: no limit)

    def __post_init__(self):
        if self.iterations < 1:
            raise InputError(f"--iterations {self.iterations} must be at least 1")
        if not self.sift_contrast > 0:
            raise InputError(f"--sift-contrast {self.sift_contrast} must be above 0")
        if not self.max_depth_spread >= 0:
            raise InputError(f"--max-depth-spread {self.max_depth_spread} must be 0 (off) or more")

    def to_json(self) -> dict:
        d = asdict(self)
        d.pop("max_image_pixels")  # does not change the result
        d.pop("matcher_weights")   # a path: the file's sha256 is among the inputs
        return d

    def pnp(self) -> PnPConfig:
        return PnPConfig(max_error=self.max_error, min_inliers=self.min_inliers, seed=self.seed)


EDGE_RADIUS = 2  # the depth-spread window is (2 r + 1)^2 pixels about the keypoint's pixel


def depth_spread(ij_M2: np.ndarray, depth_HW: np.ndarray, valid_HW: np.ndarray,
                 radius: int = EDGE_RADIUS) -> np.ndarray:
    """max/min - 1 of the valid rendered depths in the window about each pixel ``ij`` (x, y), clipped at the image
    border: 0 on a smooth surface, large where the window straddles a depth edge (a silhouette before the
    backdrop). Pixels with no reliable depth (``valid`` false) are left out; (M,)."""
    h, w = depth_HW.shape
    off = np.arange(-radius, radius + 1)
    x = np.clip(ij_M2[:, 0, None, None] + off[None, None, :], 0, w - 1)
    y = np.clip(ij_M2[:, 1, None, None] + off[None, :, None], 0, h - 1)
    d, v = depth_HW[y, x], valid_HW[y, x]  # (M, 2r+1, 2r+1)
    hi = np.where(v, d, -np.inf).max(axis=(1, 2))
    lo = np.where(v, d, np.inf).min(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(lo > 0, hi / lo - 1.0, np.inf)


def lift(kp_M2: np.ndarray, depth_HW: np.ndarray, alpha_HW: np.ndarray, K: np.ndarray, cam_from_world_34: np.ndarray,
         min_alpha: float, max_depth_spread: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Render keypoints (pixel centres at +0.5) -> world points via the rendered depth: (X (M', 3), kept mask (M,)).

    With ``max_depth_spread`` > 0 a keypoint on a depth edge is dropped too (``depth_spread`` above it): the
    rendered depth there is an opacity-weighted blend of the two surfaces, a point on neither, and SIFT puts many
    keypoints on silhouettes. Lifted, they pull PnP back toward the pose the render was made at (EXPERIMENTS.md,
    "GS-CPR's depth edges"). ``refine_query`` lifts them all again when PnP fails without them."""
    h, w = depth_HW.shape
    ij = np.floor(kp_M2).astype(np.int64)
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
    ij = np.clip(ij, 0, [w - 1, h - 1])
    z = depth_HW[ij[:, 1], ij[:, 0]]
    valid_HW = (alpha_HW >= min_alpha) & (depth_HW > 0)
    ok = inside & valid_HW[ij[:, 1], ij[:, 0]]
    if max_depth_spread > 0 and ok.any():
        ok[ok] = depth_spread(ij[ok], depth_HW, valid_HW) <= max_depth_spread
    uv1 = np.c_[kp_M2[ok], np.ones(ok.sum())]
    X_cam = (np.linalg.inv(K) @ uv1.T).T * z[ok, None]  # (M', 3)
    R, t = cam_from_world_34[:, :3], cam_from_world_34[:, 3]
    return (X_cam - t) @ R, ok  # world = R^T (X_cam - t)


def refine_query(g, rgb_HW3: np.ndarray, camera, pose_34: np.ndarray, cfg: RefineConfig, matcher) -> dict:
    """Refine one query's pose; returns the final PoseResult fields and the per-iteration record."""
    from .raster import camera_intrinsics, render

    K, _, _, _ = camera_intrinsics(camera)
    pose = np.asarray(pose_34, np.float64)[:3]
    record = {"iter_cam_from_world": [], "iter_num_matches": [], "iter_num_inliers": [], "iter_accepted": []}
    last = PoseResult(True, "", 0, 0, pose, np.zeros(0, bool))
    matches = (np.zeros((0, 2)), np.zeros((0, 3)))
    for it in range(cfg.iterations):
        if it and not record["iter_accepted"][-1]:
            # the pose did not move: this iteration would render, match and solve exactly as the last one did
            for k in record:
                record[k].append(record[k][-1].copy() if k == "iter_cam_from_world" else record[k][-1])
            continue
        view = render(g, camera, pose, background=cfg.background)
        rendered = (np.clip(view.rgb_HW3, 0, 1) * 255 + 0.5).astype(np.uint8)
        kq, kr = matcher(rgb_HW3, rendered)
        X, ok = lift(kr, view.depth_HW, view.alpha_HW, K, pose, cfg.min_alpha, cfg.max_depth_spread)
        r = solve(kq[ok], X, camera, cfg.pnp())
        if not r.success and cfg.max_depth_spread > 0:  # too few off the edges (a small object): take them all
            X, ok = lift(kr, view.depth_HW, view.alpha_HW, K, pose, cfg.min_alpha)
            r = solve(kq[ok], X, camera, cfg.pnp())
        accepted = r.success
        if accepted:
            pose, last = r.cam_from_world, r
            matches = (kq[ok], X)
        record["iter_cam_from_world"].append(pose.copy())
        record["iter_num_matches"].append(int(ok.sum()))
        record["iter_num_inliers"].append(r.num_inliers)
        record["iter_accepted"].append(accepted)
    return {"pose": pose, "last": last, "record": record, "matches": matches}


def last_accepted(record: dict) -> int:
    """The index of the last accepted iteration of a query's record (-1: none)."""
    acc = record["iter_accepted"]
    return max((i for i, a in enumerate(acc) if a), default=-1)


def confirmed(record: dict) -> bool:
    """Whether a start's refinement holds: an iteration was accepted, and the render at the pose it reached did not
    refute it (the iteration after the last accepted one, when there is one, rendered there and found fewer than
    ``min_inliers``: the pose moved somewhere that the query does not show; EXPERIMENTS.md, H-RV)."""
    last = last_accepted(record)
    return last >= 0 and last == len(record["iter_accepted"]) - 1


def write_viz(viz_dir: Path, name: str, g, rgb_HW3: np.ndarray, camera, pose0_34, out: dict, background) -> None:
    """``DIR/<name stem>_matches.png`` (the last accepted iteration's matches coloured by reprojection error under
    the final pose) and ``DIR/<name>_strip.png`` (query | render at the input pose | render at the refined pose)."""
    from .raster import render
    from .viz import labelled_strip, match_overlay, write_png

    def rendered(pose):
        return (np.clip(render(g, camera, pose, background=background).rgb_HW3, 0, 1)[:, :, ::-1] * 255 + 0.5
                ).astype(np.uint8)

    stem = (viz_dir / name).with_suffix("")  # test/000.png -> DIR/test/000_matches.png, _strip.png
    kp, X = out["matches"]
    write_png(stem.with_name(stem.name + "_matches.png"), match_overlay(rgb_HW3, kp, X, camera, out["pose"]))
    strip = labelled_strip([np.ascontiguousarray(rgb_HW3[:, :, ::-1]), rendered(pose0_34), rendered(out["pose"])],
                           ["query", "render at the input pose", "render at the refined pose"])
    write_png(stem.with_name(stem.name + "_strip.png"), strip)


def run(config: RefineConfig, poses: str | Path, scene: str | Path, images: str | Path, output: str | Path,
        queries: str | Path | None = None, poses_txt: str | Path | None = None, overwrite: bool = False,
        progress: Callable[[int, int], None] | None = None, viz_dir: str | Path | None = None,
        fallback: str | Path | None = None) -> Path:
    """Refine every query of ``poses`` (poses.h5, or hloc text with ``queries``) against the full 3DGS;
    ``fallback``: a poses.h5 whose poses are a second start (module docstring)."""
    import h5py

    from .artifacts import BatchWriter, file_input, id_algorithm, open_h5, read_meta, scene_digest
    from .gaussians import load_gaussians_shared, resolve_scene_path
    from .geometry import camera_to_text, parse_camera, read_poses, read_queries
    from .images import read_query
    from .matchers import get_matcher
    from .pnp import read_results, write_poses_txt

    poses, images, output = Path(poses), Path(images), Path(output)
    src = resolve_scene_path(scene)
    is_h5 = poses.is_file() and h5py.is_hdf5(poses)
    algorithm = "blake3"
    if is_h5:  # the scene is hashed by the algorithm of the poses' own scene_id (sha256 before BLAKE3)
        with open_h5(poses, "poses") as f:
            algorithm = id_algorithm(read_meta(f)["scene_id"])
    scene_id = scene_digest(src, algorithm)
    if is_h5:
        with open_h5(poses, "poses", scene_id=scene_id):  # poses of another scene are refused, --queries or not
            pass
        init = read_results(poses)
        cams = {n: r["camera"] for n, r in init.items()}
        if queries is not None:
            cams.update({n: camera_to_text(c) for n, c in read_queries(queries).items()})
        missing = [n for n, c in cams.items() if not c]
        if missing:
            raise InputError(f"no camera for query {missing[0]!r}: pass --queries", poses)
        start = {n: (r["cam_from_world"] if r["success"] else None, r["reason"]) for n, r in init.items()}
    else:
        if queries is None:
            raise InputError("an hloc poses file needs --queries (the cameras)", poses)
        qcams = read_queries(queries)
        est = read_poses(poses)
        cams = {n: camera_to_text(c) for n, c in qcams.items()}
        start = {n: (np.asarray(est[n].matrix()) if n in est else None, "" if n in est else "no input pose")
                 for n in qcams}
    second = {}
    if fallback is not None:
        with open_h5(fallback, "poses", scene_id=scene_id):
            pass
        second = {n: r["cam_from_world"] for n, r in read_results(fallback).items() if r["success"]}
    g = load_gaussians_shared(src)
    matcher = get_matcher(config.matcher, config.matcher_weights, sift_contrast=config.sift_contrast)
    inputs = {"poses": file_input(poses), "scene_ply": file_input(src, scene_id)}
    if fallback is not None:
        inputs["fallback"] = file_input(fallback)
    if config.matcher_weights:
        inputs["matcher_weights"] = file_input(Path(config.matcher_weights))
    with BatchWriter(output, "poses", config=config.to_json(), inputs=inputs, scene_id=scene_id,
                     overwrite=overwrite, flush_every=4) as writer:
        todo = [n for n in sorted(start) if n not in writer.done]
        for done, name in enumerate(todo, 1):
            pose0, reason = start[name]
            attrs = {"camera": cams[name]}
            begun = "poses"
            if pose0 is None and second.get(name) is not None:  # no pose to start from: the second start's
                pose0, begun = second[name], "fallback"
            if pose0 is None:
                writer.add(name, {"success": np.bool_(False), "num_matches": np.int64(0),
                                  "num_inliers": np.int64(0), "inlier_mask": np.zeros(0, bool)},
                           {**attrs, "reason": f"no initial pose ({reason})" if reason else "no initial pose"})
            else:
                cam = parse_camera(cams[name])
                rgb = read_query(images / name, cam, config.max_image_pixels)
                out = refine_query(g, rgb, cam, pose0, config, matcher)
                alt = second.get(name) if begun == "poses" else None
                if not confirmed(out["record"]) and alt is not None and \
                        not np.allclose(np.asarray(alt)[:3], np.asarray(pose0, np.float64)[:3]):
                    out2 = refine_query(g, rgb, cam, alt, config, matcher)
                    if confirmed(out2["record"]):
                        out, pose0, begun = out2, alt, "fallback"
                if viz_dir is not None:
                    write_viz(Path(viz_dir), name, g, rgb, cam, np.asarray(pose0, np.float64)[:3], out,
                              config.background)
                last, rec = out["last"], out["record"]
                ds = {"success": np.bool_(True), "cam_from_world": out["pose"],
                      "initial_cam_from_world": np.asarray(pose0, np.float64)[:3],
                      "num_matches": np.int64(last.num_matches), "num_inliers": np.int64(last.num_inliers),
                      "inlier_mask": last.inlier_mask,
                      "iter_cam_from_world": np.stack(rec["iter_cam_from_world"]),
                      "iter_num_matches": np.asarray(rec["iter_num_matches"], np.int64),
                      "iter_num_inliers": np.asarray(rec["iter_num_inliers"], np.int64),
                      "iter_accepted": np.asarray(rec["iter_accepted"], bool)}
                if confirmed(rec):
                    reason = ""
                elif last_accepted(rec) < 0:
                    reason = (f"unverified: no iteration improved (the render at the pose gave at most "
                              f"{max(rec['iter_num_inliers'], default=0)} SIFT inliers, {config.min_inliers} needed); "
                              "the input pose is kept")
                else:
                    reason = (f"unverified: the render at the refined pose gave "
                              f"{rec['iter_num_inliers'][last_accepted(rec) + 1]} SIFT inliers ({config.min_inliers} "
                              "needed)")
                writer.add(name, ds, {**attrs, "reason": reason, **({"start": begun} if fallback is not None else {})})
            if progress:
                progress(done, len(todo))
    write_poses_txt(output, Path(poses_txt) if poses_txt else output.with_suffix(".txt"))
    return output
