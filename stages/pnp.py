"""Stage ``pnp``: matches.h5 -> poses.h5 (+ hloc poses.txt), LO-RANSAC PnP with non-linear refinement.

pycolmap's ``estimate_and_refine_absolute_pose`` with every RANSAC option set here (pycolmap's own 12 px
default is not ours): the threshold is in pixels of the original image and the query camera's full model,
distortion included, is used. A query with fewer than ``min_matches`` matches, a RANSAC failure or fewer than
``min_inliers`` inliers is stored with ``success = false`` and the reason; no pose is made up.

The threshold follows the precision of the matches unless given (``max_error=None``, "auto"): a network match
is placed to within a few network pixels, so the threshold is ``AUTO_NET_PX`` network pixels (6 for a model
with a fine level, 8 = one coarse cell for a coarse-only model) times the query's resize factor (the larger of
width and height), e.g. 12 px for a 640 x 480 photo matched at 320 x 240; matches without a network size
(ground-truth or external ones) get ``DEFAULT_MAX_ERROR``, and matches whose group carries a ``pixel_error``
(the render map's SIFT matches, :mod:`stages.render_map`) get that. A failed query whose matches carry a ``reason``
(too few features) reports it before its own.

RANSAC draws at least ``min_num_trials`` = 1,000 samples before its confidence may stop it. With ~40 % inliers
the 99.999 % confidence stops pycolmap's P3P after ~170 samples, and a network's matches hold many near-equal
consensus sets (neighbour-cell matches displaced along the same direction), so which one an early stop lands on
is a coin toss (EXPERIMENTS.md, H-T).

With the scene (``run(..., scene=)``: the 3DGS the matches were made against) each pose is solved again on the
matches whose scene point the 3DGS shows at that pose: its z-depth is rendered there and a point counts as seen when
it lies inside the image, in front, and within ``visibility_tol`` (relative) of the rendered depth, the test the
training's ground truth makes (:func:`stages.data.gt.depth_agrees`). A network matches points that the view
does not see (behind a wall, outside the frame) to some cell; near their projection such matches are consistent
enough to stay RANSAC inliers and pull the pose off. The depth render is the only use of the scene: no pixels are
matched again (that is ``refine``). ``visibility_passes`` times, each from the latest pose; a re-solve that fails
keeps the pose before it (EXPERIMENTS.md, "H-VR"). The depth is that of a render at 320 px on the long side
(``visibility_side``; H-S2), and only at the pixels the points fall in (:func:`stages.raster.render_depth_at`: the
test reads one depth per point, so the rest of the image is not composited; H-SP).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import InputError


DEFAULT_MAX_ERROR = 8.0  # original pixels, for matches that carry no network size
AUTO_NET_PX = {True: 6.0, False: 8.0}  # network pixels, by whether the model has a fine level
VISIBILITY_TOL = 0.1  # relative depth tolerance of the visibility re-solve (H-VR)
VISIBILITY_SIDE = 320  # long side of the visibility test's depth render (0: the query's own size; H-VS)


def auto_max_error(model_cfg, scale_xy: tuple[float, float]) -> float:
    """The "auto" RANSAC threshold in original pixels for a model (ModelConfig or its JSON) whose network image
    is ``scale_xy`` times smaller than the query on each axis."""
    fine = model_cfg.get("fine_level", True) if isinstance(model_cfg, dict) else model_cfg.fine_level
    return AUTO_NET_PX[bool(fine)] * max(scale_xy)


@dataclass(frozen=True)
class PnPConfig:
    max_error: float | None = None  # RANSAC inlier threshold, original-image pixels (None: auto, see above)
    min_inlier_ratio: float = 0.01
    confidence: float = 0.99999
    min_num_trials: int = 1_000  # see the module docstring: fewer lands on a random one of near-equal consensus sets
    max_num_trials: int = 10_000
    min_matches: int = 4
    min_inliers: int = 6
    refine: bool = True
    seed: int = 0
    visibility_passes: int = 2  # re-solves on the matches the scene shows at the pose (needs the scene; 0: off)
    visibility_tol: float = VISIBILITY_TOL
    visibility_side: int = VISIBILITY_SIDE

    def __post_init__(self):
        if self.max_error is not None and self.max_error <= 0:
            raise InputError(f"--max-error {self.max_error} must be positive")
        if not 1 <= self.min_num_trials <= self.max_num_trials:
            raise InputError(f"--min-trials {self.min_num_trials} must be between 1 and --max-trials "
                             f"{self.max_num_trials}")
        if self.min_matches < 4:
            raise InputError("PnP needs at least 4 matches (min_matches >= 4)")
        if self.visibility_passes < 0:
            raise InputError(f"--visibility-passes {self.visibility_passes} must be 0 or more")
        if not self.visibility_tol > 0:
            raise InputError(f"--visibility-tol {self.visibility_tol} must be positive")
        if self.visibility_side < 0:
            raise InputError(f"--visibility-side {self.visibility_side} must be 0 (the query's size) or more")

    def to_json(self) -> dict:
        return asdict(self)


@dataclass
class PoseResult:
    success: bool
    reason: str
    num_matches: int
    num_inliers: int = 0
    cam_from_world: np.ndarray | None = None  # (3, 4) float64
    inlier_mask: np.ndarray | None = None     # (M,) bool
    visible_mask: np.ndarray | None = None    # (M,) bool: the matches the last visibility re-solve kept


def solve(points2D_M2: np.ndarray, points3D_M3: np.ndarray, camera, cfg: PnPConfig) -> PoseResult:
    """One query: LO-RANSAC + refinement, or a failure with its reason."""
    import pycolmap

    m = len(points2D_M2)
    if m < cfg.min_matches:
        return PoseResult(False, f"only {m} matches (need {cfg.min_matches})", m, 0, None, np.zeros(m, bool))
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = DEFAULT_MAX_ERROR if cfg.max_error is None else cfg.max_error
    est.ransac.min_inlier_ratio = cfg.min_inlier_ratio
    est.ransac.confidence = cfg.confidence
    est.ransac.min_num_trials = cfg.min_num_trials
    est.ransac.max_num_trials = cfg.max_num_trials
    est.ransac.random_seed = cfg.seed
    ref = pycolmap.AbsolutePoseRefinementOptions()
    if not cfg.refine:
        ref.max_num_iterations = 0
    ret = pycolmap.estimate_and_refine_absolute_pose(np.asarray(points2D_M2, np.float64),
                                                     np.asarray(points3D_M3, np.float64), camera, est, ref)
    if ret is None:
        return PoseResult(False, "RANSAC found no pose", m, 0, None, np.zeros(m, bool))
    mask = np.asarray(ret["inlier_mask"], bool)
    n_in = int(mask.sum())
    if n_in < cfg.min_inliers:
        return PoseResult(False, f"only {n_in} inliers (need {cfg.min_inliers})", m, n_in, None, mask)
    M = np.asarray(ret["cam_from_world"].matrix(), np.float64)
    if not np.all(np.isfinite(M)):
        return PoseResult(False, "non-finite pose", m, n_in, None, mask)
    return PoseResult(True, "", m, n_in, M, mask)


def _in_view(camera, cam_from_world_34: np.ndarray, points3D_M3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(camera coordinates (M, 3), (M,) bool): the points in front of ``camera`` and inside its image through the
    full camera model."""
    from .geometry.cameras import project

    M = np.asarray(cam_from_world_34, np.float64)[:3]
    X = np.asarray(points3D_M3, np.float64)
    Xc = X @ M[:, :3].T + M[:, 3]
    uv, _ = project(camera, M, X)
    inside = (Xc[:, 2] > 1e-2) & np.isfinite(uv).all(1)
    inside[inside] &= ((uv[inside, 0] >= 0) & (uv[inside, 0] < camera.width) & (uv[inside, 1] >= 0)
                       & (uv[inside, 1] < camera.height))
    return Xc, inside


def visible_matches(points3D_M3: np.ndarray, camera, cam_from_world_34: np.ndarray, depth_HW: np.ndarray,
                    rel_tol: float) -> np.ndarray:
    """(M,) bool: the points a z-depth render ``depth_HW`` of ``camera`` at ``cam_from_world`` shows (in front,
    inside the image through the full camera model, on the rendered surface within ``rel_tol``). The render may be
    smaller than the camera: it is read through the camera resized to it."""
    from .data.gt import depth_agrees
    from .geometry.cameras import scaled_camera

    Xc, inside = _in_view(camera, cam_from_world_34, points3D_M3)
    dcam = camera
    if depth_HW.shape != (camera.height, camera.width):
        dcam = scaled_camera(camera, depth_HW.shape[1], depth_HW.shape[0])
    vis = np.zeros(len(Xc), bool)
    vis[np.flatnonzero(inside)] = depth_agrees(Xc[inside], dcam, depth_HW, rel_tol)
    return vis


def visible_points(gaussians, camera, cam_from_world_34: np.ndarray, points3D_M3: np.ndarray, rel_tol: float,
                   max_side: int = VISIBILITY_SIDE) -> np.ndarray:
    """:func:`visible_matches` against the z-depth of ``camera``'s view rendered at ``max_side`` pixels on its long
    side (0, or a camera no larger: its own size), rendered only at the pixels that the test reads (the points'
    pinhole projections into the render): (M,) bool."""
    from .data.gt import depth_close, render_pixels
    from .geometry.cameras import scaled_camera
    from .raster import render_depth_at

    Xc, inside = _in_view(camera, cam_from_world_34, points3D_M3)
    w, h = int(camera.width), int(camera.height)
    dcam = camera
    if 0 < max_side < max(w, h):
        s = max_side / max(w, h)
        dcam = scaled_camera(camera, max(1, round(w * s)), max(1, round(h * s)))
    vis = np.zeros(len(Xc), bool)
    Xi = Xc[inside]
    if not len(Xi):
        return vis
    dw = int(dcam.width)
    ij = render_pixels(Xi, dcam, (int(dcam.height), dw))
    flat, back = np.unique(ij[:, 1] * dw + ij[:, 0], return_inverse=True)  # each pixel rendered once
    d = render_depth_at(gaussians, dcam, np.asarray(cam_from_world_34, np.float64)[:3], np.c_[flat % dw, flat // dw])
    vis[np.flatnonzero(inside)] = depth_close(Xi[:, 2], d[back], rel_tol)
    return vis


def solve_visible(points2D_M2: np.ndarray, points3D_M3: np.ndarray, camera, cfg: PnPConfig, gaussians) -> PoseResult:
    """:func:`solve`, then ``cfg.visibility_passes`` re-solves on the matches whose point ``gaussians`` (the full
    3DGS) show at the latest pose; masks stay over all M matches. A re-solve that fails ends the passes and keeps
    the pose before it."""
    r = solve(points2D_M2, points3D_M3, camera, cfg)
    kp, X = np.asarray(points2D_M2, np.float64), np.asarray(points3D_M3, np.float64)
    for _ in range(cfg.visibility_passes):
        if not r.success:
            break
        keep = visible_points(gaussians, camera, r.cam_from_world, X, cfg.visibility_tol, cfg.visibility_side)
        r2 = solve(kp[keep], X[keep], camera, cfg)
        if not r2.success:
            break
        mask = np.zeros(len(kp), bool)
        mask[np.flatnonzero(keep)] = r2.inlier_mask
        r = PoseResult(True, "", len(kp), r2.num_inliers, r2.cam_from_world, mask, keep)
    return r


def result_datasets(r: PoseResult) -> tuple[dict, dict]:
    """(datasets, attrs) of one query group in poses.h5."""
    ds = {"success": np.bool_(r.success), "num_matches": np.int64(r.num_matches),
          "num_inliers": np.int64(r.num_inliers),
          "inlier_mask": r.inlier_mask if r.inlier_mask is not None else np.zeros(r.num_matches, bool)}
    if r.success:
        ds["cam_from_world"] = r.cam_from_world
    if r.visible_mask is not None:
        ds["visible_mask"] = r.visible_mask
    return ds, {"reason": r.reason}


def run(config: PnPConfig, matches: str | Path, output: str | Path, poses_txt: str | Path | None = None,
        overwrite: bool = False, progress: Callable[[int, int], None] | None = None,
        scene: str | Path | None = None) -> Path:
    """Solve every query of ``matches``; write poses.h5 and the hloc text file (default: beside, .txt). With
    ``scene`` (the 3DGS .ply or scene folder the matches were made against) and ``visibility_passes`` > 0, each
    pose is solved again on the matches the scene shows at it (module docstring); without, the config written
    says ``visibility_passes = 0``."""
    from dataclasses import replace

    from .artifacts import (BatchWriter, file_input, id_algorithm, open_h5, query_datasets, query_names, read_meta,
                            scene_digest)
    from .geometry import parse_camera

    output = Path(output)
    if scene is None:
        config = replace(config, visibility_passes=0)
    with open_h5(matches, "matches") as f:
        scene_id, model_id = str(f.attrs["scene_id"]), f.attrs.get("model_id")
        model_cfg = read_meta(f).get("config", {}).get("model", {})
        names = query_names(f)
        inputs = {"matches": file_input(matches)}
        gaussians = None
        if config.visibility_passes > 0:
            from .gaussians import load_gaussians_shared, resolve_scene_path

            src = resolve_scene_path(scene)
            if scene_digest(src, id_algorithm(scene_id)) != scene_id:
                raise InputError(f"--scene {src} is not the scene these matches were made against "
                                 f"(their scene_id is {scene_id[:16]}...)", matches)
            inputs["scene_ply"] = file_input(src, scene_id)
            gaussians = load_gaussians_shared(src)
        with BatchWriter(output, "poses", config=config.to_json(), inputs=inputs, scene_id=scene_id,
                         model_id=None if model_id is None else str(model_id), overwrite=overwrite) as writer:
            todo = [n for n in names if n not in writer.done]
            for done, name in enumerate(todo, 1):
                g = query_datasets(f, name, "matches", matches)
                try:
                    cam = parse_camera(str(g.attrs["camera"]))
                except (KeyError, InputError) as e:
                    raise InputError(f"query {name}: no valid camera attribute ({e})", matches) from None
                kp, X = g["keypoints"][...], g["points3D"][...]
                if kp.ndim != 2 or kp.shape[1:] != (2,) or X.shape != (len(kp), 3):
                    raise InputError(f"query {name}: keypoints {kp.shape} and points3D {X.shape} are not (M, 2) "
                                     "and (M, 3)", matches)
                qcfg = config
                if config.max_error is None:
                    qcfg = replace(config, max_error=DEFAULT_MAX_ERROR)
                    if "pixel_error" in g.attrs:  # the matcher's own precision (render-map SIFT matches)
                        qcfg = replace(config, max_error=float(g.attrs["pixel_error"]))
                    elif "network_size" in g.attrs and "image_size" in g.attrs:
                        (w, h), (wn, hn) = g.attrs["image_size"], g.attrs["network_size"]
                        qcfg = replace(config, max_error=auto_max_error(model_cfg, (w / wn, h / hn)))
                r = solve(kp, X, cam, qcfg) if gaussians is None else solve_visible(kp, X, cam, qcfg, gaussians)
                if not r.success and g.attrs.get("reason"):  # what the matcher found wanting (too few features)
                    r.reason = f"{g.attrs['reason']}; {r.reason}"
                ds, attrs = result_datasets(r)
                writer.add(name, ds, {**attrs, "camera": str(g.attrs["camera"]), "max_error": qcfg.max_error})
                if progress:
                    progress(done, len(todo))
    write_poses_txt(output, Path(poses_txt) if poses_txt else output.with_suffix(".txt"))
    return output


def read_results(path: str | Path) -> dict[str, dict]:
    """{name: {success, reason, num_matches, num_inliers, cam_from_world or None}} of a poses.h5."""
    from .artifacts import open_h5, query_datasets, query_names

    out = {}
    with open_h5(path, "poses") as f:
        for name in query_names(f):
            g = query_datasets(f, name, "poses", path)
            out[name] = {"success": bool(g["success"][()]), "reason": str(g.attrs.get("reason", "")),
                         "retry": str(g.attrs.get("retry", "")),
                         "camera": str(g.attrs.get("camera", "")),
                         "num_matches": int(g["num_matches"][()]), "num_inliers": int(g["num_inliers"][()]),
                         "cam_from_world": g["cam_from_world"][...] if "cam_from_world" in g else None}
    return out


def write_poses_txt(poses_h5: Path, txt: Path) -> Path:
    """hloc ``name qw qx qy qz tx ty tz`` for localized queries; failures as ``# name: reason`` comments (one line a
    query; an unverified pose's reason is in the .h5, the table and the JSON summary)."""
    from .artifacts import atomic_path
    from .geometry import format_pose, rigid_from_matrix

    lines = []
    for name, r in read_results(poses_h5).items():
        if r["success"]:
            lines.append(f"{name} {format_pose(rigid_from_matrix(r['cam_from_world']))}\n")
        else:
            lines.append(f"# {name}: not localized ({r['reason']})\n")
    with atomic_path(txt) as tmp:
        tmp.write_text("".join(lines))
    return txt


def summary(path: str | Path) -> dict:
    res = read_results(path)
    ok = [r for r in res.values() if r["success"]]
    return {"output": str(path), "num_queries": len(res), "num_localized": len(ok),
            "median_inliers": float(np.median([r["num_inliers"] for r in ok])) if ok else 0.0,
            "failures": {n: r["reason"] for n, r in res.items() if not r["success"]}}
