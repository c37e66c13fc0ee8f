"""A map from renders: localize a scene with no training (``encode-scene --map render``, ``match``/``localize
--map render``).

Building (:func:`build`): the 3DGS is rendered (RGB and expected z-depth, the project's rasterizer) at a set of
views: where the mapping cameras were when they are known (a scene folder's training views: sparse/0,
transforms.json, cameras.json, a synth folder; every 8th held out as training holds it out), otherwise views
sampled over the scene (``orbit``: two spheres of cameras about an object, looking at its centre; ``inside``:
positions in a room's free space, each looking in 12 directions; ``auto`` tells them apart by whether a camera
at the scene's centre is surrounded by surfaces); with cameras, ``extra_views`` sampled views are added (views where
no photo was taken; EXPERIMENTS.md, H-RM).
Sampled views keep world z up in the image, which matters to nothing downstream (SIFT is rotation invariant). Each
render's OpenCV SIFT keypoints are lifted to 3D with its
depth (leaving out depth edges and pixels of low opacity, as refine does) and stored with their descriptors and
the view they came from.

The artifact (format ``render_map``): ``points3D (N, 3)`` float32, ``descriptors (N, 128)`` uint8 (OpenCV's SIFT
values are integers up to 255), ``keypoints (N, 2)`` in the render, ``view_index (N,)`` int32, and
``views/cam_from_world (V, 3, 4)``, ``views/names``, ``views/cameras`` (text); attributes ``views_source``,
``num_views``, ``num_points``, ``seconds`` (the build: loading, sampling views, rendering, SIFT, lifting).

Matching (:func:`match_run`): the query's SIFT features (the image resized to at most ``max_query_side`` pixels
on its long side) are matched to the map in two steps: every query descriptor's nearest neighbour among all
map descriptors votes for its view, the ``retrieval`` views with most votes are kept, and against each of them
the query's descriptors are matched with Lowe's ratio test; the pooled matches are written as the same
``matches.h5`` that ``pnp`` reads (``point_ids`` are rows of the map), with the attribute ``pixel_error`` (pnp's
auto RANSAC threshold for them) and, when the query or the retrieved views hold too few features to solve a pose,
a ``reason`` that pnp reports. Nearest neighbours are exact (a matrix product over the map, in blocks), not
approximate. With a prior pose (a poses.h5 of the queries): guided matching, :func:`guided_features` ("H-RMG").
"""
from __future__ import annotations

import hashlib
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import InputError
from .images import DEFAULT_MAX_PIXELS
from .matchers.sift import CONTRAST as SIFT_CONTRAST

VIEW_SOURCES = ("auto", "cameras", "orbit", "inside")
SIFT_PIXEL_ERROR = 4.0  # pnp's RANSAC threshold for SIFT matches, in pixels of the image SIFT ran on
MIN_FEATURES = 8       # fewer query keypoints or matches than this: "too few features"
NN_BLOCK = 64_000_000  # float32 similarities computed at once in the nearest-neighbour search


@dataclass(frozen=True)
class RenderMapConfig:
    views: str = "auto"          # auto | cameras | orbit | inside (module docstring)
    num_views: int = 150         # sampled views (orbit, inside)
    extra_views: int = 300       # with cameras: this many sampled views added (inside or orbit, as auto)
    max_side: int = 640          # renders' long side in pixels (a mapping camera is scaled to it)
    fov_deg: float = 60.0        # sampled views' horizontal field of view (4:3 images of max_side)
    max_keypoints: int = 2000    # SIFT keypoints per render
    sift_contrast: float = SIFT_CONTRAST
    min_alpha: float = 0.5
    max_depth_spread: float = 0.02
    seed: int = 0

    def __post_init__(self):
        if self.views not in VIEW_SOURCES:
            raise InputError(f"--map-views {self.views!r}: expected one of {', '.join(VIEW_SOURCES)} or a scene "
                             "folder with cameras")
        if self.num_views < 1 or self.max_side < 16 or self.max_keypoints < 1:
            raise InputError("--map-num-views, the render size and the keypoints per view must be positive")

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class RenderMatchConfig:
    retrieval: int = 10         # map views matched per query (by votes of nearest neighbours)
    ratio: float = 0.8          # Lowe's ratio test
    max_query_side: int = 1024  # the query image is resized to at most this long side for SIFT
    max_keypoints: int = 4000   # SIFT keypoints per query
    guided_radius: float = 0.03  # guided (a prior pose): candidates within this share of the image's long side
    visibility_tol: float = 0.1  # guided: relative depth tolerance of the visibility test (pnp's)
    max_image_pixels: int = DEFAULT_MAX_PIXELS

    def __post_init__(self):
        if self.retrieval < 1:
            raise InputError(f"--retrieval {self.retrieval} must be at least 1")
        if not 0 < self.ratio <= 1:
            raise InputError(f"--ratio {self.ratio} must be in (0, 1]")

    def to_json(self) -> dict:
        d = asdict(self)
        d.pop("max_image_pixels")  # does not change the result
        return d


# ---------------------------------------------------------------------------------------------- views


def _pose(R: np.ndarray, C: np.ndarray) -> np.ndarray:
    return np.concatenate([R, (-R @ C)[:, None]], 1)


def sampled_camera(cfg: RenderMapConfig):
    from .geometry import make_camera

    w, h = cfg.max_side, max(8, int(round(cfg.max_side * 3 / 4)))
    f = (w / 2) / math.tan(math.radians(cfg.fov_deg) / 2)
    return make_camera("PINHOLE", w, h, [f, f, w / 2, h / 2])


def _fibonacci(n: int) -> np.ndarray:
    """n unit directions spread evenly over the sphere."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z * z)
    return np.c_[r * np.cos(phi), r * np.sin(phi), z]


def _look(C, target) -> np.ndarray:
    from .synthlib.paths import look_at

    f = np.asarray(target, float) - C
    up = (0.0, 0.0, 1.0) if abs(f[2]) < 0.95 * np.linalg.norm(f) else (0.0, 1.0, 0.0)
    return look_at(C, target, up=up)


def scene_frame(g) -> tuple[np.ndarray, np.ndarray]:
    """(centre (3,), half extents (3,)) of the opaque Gaussians' 2-98 % box (robust to floaters)."""
    X = g.means_N3[g.opacities_N >= 0.5] if (g.opacities_N >= 0.5).sum() >= 16 else g.means_N3
    lo, hi = np.percentile(X, 2, axis=0), np.percentile(X, 98, axis=0)
    return (lo + hi) / 2, np.maximum((hi - lo) / 2, 1e-6)


def is_inside(g, centre: np.ndarray) -> bool:
    """Whether a camera at ``centre`` is surrounded by surfaces (a room) rather than outside them (an object): six
    90-degree renders along the axes are mostly covered."""
    from .geometry import make_camera
    from .raster import render

    cam = make_camera("PINHOLE", 32, 32, [16.0, 16.0, 16.0, 16.0])
    cover = []
    for d in np.r_[np.eye(3), -np.eye(3)]:
        cover.append(float((render(g, cam, _pose(_look(centre, centre + d), centre)).alpha_HW > 0.5).mean()))
    return float(np.mean(cover)) >= 0.8


def sampled_views(g, cfg: RenderMapConfig, kind: str) -> list[tuple[str, object, np.ndarray]]:
    """[(name, camera, cam_from_world)] sampled over the scene: ``orbit`` or ``inside`` (module docstring)."""
    from .raster import render

    cam = sampled_camera(cfg)
    centre, half = scene_frame(g)
    rng = np.random.default_rng(cfg.seed)
    views = []
    if kind == "orbit":
        rho = float(np.linalg.norm(half))
        dirs = _fibonacci(cfg.num_views)
        for i, d in enumerate(dirs):
            C = centre + d * rho * (2.0 if i % 2 == 0 else 1.4)
            views.append((f"orbit/{i:04d}", cam, _pose(_look(C, centre), C)))
        return views
    # inside: positions in the free space (nothing nearer than 15 % of the box's half extent), 12 headings each
    dirs = _fibonacci(12)
    near = 0.15 * float(np.median(half))
    per = len(dirs)
    tries = 0
    while len(views) < cfg.num_views and tries < 20 * cfg.num_views:
        tries += 1
        C = centre + rng.uniform(-0.7, 0.7, 3) * half
        kept = []
        for d in dirs:
            P = _pose(_look(C, C + d), C)
            r = render(g, _small(cam), P)
            dep = r.depth_HW[r.alpha_HW > 0.5]
            if (r.alpha_HW > 0.5).mean() >= 0.85 and dep.size and np.percentile(dep, 2) >= near:
                kept.append(P)
        if len(kept) >= per // 2:  # a free spot: most directions see surfaces, none too close
            views += [(f"inside/{len(views) + k:04d}", cam, P) for k, P in enumerate(kept)]
    return views[:cfg.num_views]


def _small(cam):
    from .geometry import scaled_camera

    return scaled_camera(cam, 64, 48)


def camera_views(folder: Path, max_side: int) -> list[tuple[str, object, np.ndarray]]:
    """The training views of a scene folder, their cameras scaled to ``max_side`` on the long side (up or down:
    a small capture's views rendered larger hold far more SIFT points; EXPERIMENTS.md, H-RM)."""
    from .data.scenes import load_scene_data
    from .geometry import scaled_camera

    views = []
    for v in load_scene_data(folder).train:
        cam = v.camera
        s = max_side / max(cam.width, cam.height)
        if abs(s - 1) > 1e-9:
            cam = scaled_camera(cam, max(1, int(round(cam.width * s))), max(1, int(round(cam.height * s))))
        views.append((v.name, cam, np.asarray(v.cam_from_world, np.float64)[:3]))
    if not views:
        raise InputError("has no training views to render the map at", folder)
    return views


# ---------------------------------------------------------------------------------------------- build


def build(cfg: RenderMapConfig, scene: str | Path, output: str | Path, cameras: str | Path | None = None,
          overwrite: bool = False, progress: Callable[[int, int], None] | None = None,
          log: Callable[[str], None] = lambda m: None) -> Path:
    """Render the views, detect, lift and write the map (cached: an up-to-date file is kept). ``scene``: a 3DGS
    file or INRIA folder, or a scene folder (its 3DGS and, for ``views`` auto or cameras, its training views);
    ``cameras``: a scene folder whose training views are rendered (views auto or cameras)."""
    from .artifacts import file_input, is_up_to_date, scene_digest, write_h5
    from .gaussians import load_gaussians
    from .geometry import camera_to_text
    from .matchers.sift import SiftMatcher
    from .raster import camera_intrinsics, render
    from .refine import lift

    output = Path(output)
    src, cam_folder = scene_source(scene, cameras, cfg.views)
    scene_id = scene_digest(src)
    inputs = {"scene_ply": file_input(src, scene_id)}
    views = []
    if cam_folder is not None:
        views = camera_views(cam_folder, cfg.max_side)
        digest = hashlib.sha256("".join(f"{n} {camera_to_text(c)} {np.round(P, 9).tolist()}\n"
                                        for n, c, P in views).encode()).hexdigest()
        inputs["cameras"] = {"path": str(cam_folder.resolve()), "count": len(views), "sha256": digest}
    elif cfg.views == "cameras":
        raise InputError("--map-views cameras needs a scene folder with cameras (sparse/0, transforms.json, "
                         "cameras.json)", scene)
    # sampled views follow from the scene and the config alone: an up-to-date file is known before sampling them
    if not overwrite and is_up_to_date(output, "render_map", cfg.to_json(), inputs):
        return output
    t0 = time.time()
    g = load_gaussians(src)
    source = f"cameras of {cam_folder}" if cam_folder is not None else "sampled"
    n_sampled = cfg.extra_views if cam_folder is not None else cfg.num_views
    if n_sampled:
        kind = cfg.views if cfg.views in ("orbit", "inside") else (
            "inside" if is_inside(g, scene_frame(g)[0]) else "orbit")
        sampled = sampled_views(g, replace(cfg, num_views=n_sampled), kind)
        if not sampled and cam_folder is None:
            raise InputError(f"no free viewpoint found inside the scene for {kind} views; try --map-views orbit", src)
        views += sampled
        source += f" + {len(sampled)} sampled: {kind}" if cam_folder is not None else f": {kind}"
    log(f"render map: {len(views)} views ({source})")
    sift = SiftMatcher(max_keypoints=cfg.max_keypoints, contrast=cfg.sift_contrast)
    P, D, KP, V = [], [], [], []
    for i, (name, cam, M) in enumerate(views):
        K, *_ = camera_intrinsics(cam)
        r = render(g, cam, M)
        rgb = (np.clip(r.rgb_HW3, 0, 1) * 255 + 0.5).astype(np.uint8)
        kp, desc = sift.detect(rgb)
        X, ok = lift(kp, r.depth_HW, r.alpha_HW, K, M, cfg.min_alpha, cfg.max_depth_spread)
        P.append(X.astype(np.float32))
        D.append(np.clip(np.round(desc[ok]), 0, 255).astype(np.uint8))
        KP.append(kp[ok].astype(np.float32))
        V.append(np.full(int(ok.sum()), i, np.int32))
        if progress:
            progress(i + 1, len(views))
    seconds = time.time() - t0

    def fill(f):
        import h5py

        f.create_dataset("points3D", data=np.concatenate(P).reshape(-1, 3))
        f.create_dataset("descriptors", data=np.concatenate(D).reshape(-1, 128))
        f.create_dataset("keypoints", data=np.concatenate(KP).reshape(-1, 2))
        f.create_dataset("view_index", data=np.concatenate(V))
        grp = f.create_group("views")
        grp.create_dataset("cam_from_world", data=np.stack([M for _, _, M in views]))
        grp.create_dataset("names", data=np.array([n for n, _, _ in views], dtype=object),
                           dtype=h5py.string_dtype())
        grp.create_dataset("cameras", data=np.array([camera_to_text(c) for _, c, _ in views], dtype=object),
                           dtype=h5py.string_dtype())
        f.attrs["views_source"] = source
        f.attrs["num_views"] = len(views)
        f.attrs["num_points"] = int(sum(len(p) for p in P))
        f.attrs["seconds"] = round(seconds, 2)
        f.attrs["detector"] = "opencv-sift"

    write_h5(output, "render_map", config=cfg.to_json(), inputs=inputs, scene_id=scene_id, fill=fill)
    return output


def scene_source(scene: str | Path, cameras: str | Path | None, views: str) -> tuple[Path, Path | None]:
    """(the 3DGS file, the folder whose cameras are rendered or None for sampled views)."""
    from .data.scenes import load_scene_data
    from .gaussians import resolve_scene_path

    scene = Path(scene)
    folder = None
    if cameras is not None:
        folder = Path(cameras)
    elif scene.is_dir() and views in ("auto", "cameras") and _has_cameras(scene):
        folder = scene
    if scene.is_dir() and not (scene / "point_cloud.ply").is_file() and not (scene / "point_cloud").is_dir():
        src = load_scene_data(scene).ply
        if not src.is_file():
            raise InputError("holds no 3DGS (scene.ply, point_cloud.ply or point_cloud/iteration_*)", scene)
    else:
        src = resolve_scene_path(scene)
    if folder is not None and views in ("orbit", "inside"):
        raise InputError(f"--map-views {views} samples views; leave out the cameras folder or use auto")
    return src, folder


def parse_views(text: str) -> tuple[str, Path | None]:
    """``--map-views``: a view source (auto, cameras, orbit, inside) -> (it, None); anything else is a scene folder
    whose cameras are rendered -> ("cameras", the folder)."""
    return (text, None) if text in VIEW_SOURCES else ("cameras", Path(text))


def _has_cameras(folder: Path) -> bool:
    return any((folder / p).exists() for p in ("synth.json", "sparse/0", "transforms.json", "cameras.json"))


def load_map(path: str | Path, scene_id: str | None = None) -> dict:
    from .artifacts import open_h5, read_meta

    with open_h5(path, "render_map", scene_id=scene_id) as f:
        meta = read_meta(f)
        return {"points3D": f["points3D"][...], "descriptors": f["descriptors"][...],
                "view_index": f["view_index"][...], "num_views": int(f.attrs["num_views"]),
                "scene_id": meta["scene_id"], "config": meta["config"],
                "views_source": str(f.attrs.get("views_source", ""))}


def summary(path: str | Path) -> dict:
    from .artifacts import open_h5

    with open_h5(path, "render_map") as f:
        counts = np.bincount(f["view_index"][...], minlength=int(f.attrs["num_views"]))
        return {"output": str(path), "scene_id": str(f.attrs["scene_id"]), "views_source": str(f.attrs["views_source"]),
                "num_views": int(f.attrs["num_views"]), "num_points": int(f.attrs["num_points"]),
                "median_points_per_view": float(np.median(counts)) if len(counts) else 0.0,
                "seconds": float(f.attrs["seconds"])}


def is_render_map(path: str | Path) -> bool:
    import h5py

    path = Path(path)
    if not (path.is_file() and h5py.is_hdf5(path)):
        return False
    with h5py.File(path, "r") as f:
        fmt = f.attrs.get("format")
    return (fmt.decode() if isinstance(fmt, bytes) else fmt) == "render_map"


# ---------------------------------------------------------------------------------------------- matching


class MapIndex:
    """The map's descriptors for nearest-neighbour search (unit-normalised float32) and their views."""

    def __init__(self, m: dict):
        D = m["descriptors"].astype(np.float32)
        self.D = D / np.maximum(np.linalg.norm(D, axis=1, keepdims=True), 1e-6)
        self.X = m["points3D"]
        self.view = m["view_index"].astype(np.int64)
        self.num_views = m["num_views"]
        order = np.argsort(self.view, kind="stable")
        self.rows = np.split(order, np.cumsum(np.bincount(self.view, minlength=self.num_views))[:-1])


def match_features(index: MapIndex, desc_M128: np.ndarray, cfg: RenderMatchConfig
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(query rows (K,), map rows (K,), scores (K,) = 1 - ratio, retrieved views) of one query's descriptors."""
    none = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(0, np.int64))
    if len(desc_M128) < 2 or len(index.D) < 2:
        return none
    q = desc_M128.astype(np.float32)
    q /= np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-6)
    step = max(1, int(NN_BLOCK // max(len(index.D), 1)))  # query rows a block: the similarities stay under 256 MB
    nn = np.concatenate([(q[i:i + step] @ index.D.T).argmax(1) for i in range(0, len(q), step)])
    votes = np.bincount(index.view[nn], minlength=index.num_views)
    top = [int(v) for v in np.argsort(-votes, kind="stable")[:cfg.retrieval] if votes[v] > 0]
    qi, mi, sc = [], [], []
    for v in top:
        rows = index.rows[v]
        if len(rows) < 2:
            continue
        sim = q @ index.D[rows].T  # cosine; for unit vectors the distance is sqrt(2 - 2 sim)
        two = np.argpartition(-sim, 1, axis=1)[:, :2]
        s2 = np.take_along_axis(sim, two, 1)
        first = s2.argmax(1)
        best = two[np.arange(len(q)), first]
        d1 = np.sqrt(np.maximum(2 - 2 * s2[np.arange(len(q)), first], 0))
        d2 = np.sqrt(np.maximum(2 - 2 * s2[np.arange(len(q)), 1 - first], 0))
        ok = d1 < cfg.ratio * d2
        qi.append(np.flatnonzero(ok))
        mi.append(rows[best[ok]])
        sc.append((1 - d1[ok] / np.maximum(d2[ok], 1e-9)).astype(np.float32))
    if not qi:
        return none
    return np.concatenate(qi), np.concatenate(mi), np.concatenate(sc), np.asarray(top, np.int64)


def guided_features(index: MapIndex, kp_M2: np.ndarray, desc_M128: np.ndarray, camera, cam_from_world: np.ndarray,
                    depth_HW: np.ndarray, cfg: RenderMatchConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(query rows, map rows, scores = 1 - ratio) of guided matching around a prior pose: each query keypoint is
    matched among the map points the 3DGS shows at the prior (``depth_HW`` rendered there) whose projection lies
    within ``guided_radius`` x the image's long side of it, by descriptor with the ratio test; a runner-up within 2 %
    of the depth of the best in 3D is the same surface point seen from another view and does not count against it."""
    from scipy.spatial import cKDTree

    from .geometry.cameras import project
    from .pnp import visible_matches

    none = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))
    if len(kp_M2) == 0 or len(index.X) == 0:
        return none
    P = np.asarray(cam_from_world, np.float64)[:3]
    vis = np.flatnonzero(visible_matches(index.X, camera, P, depth_HW, cfg.visibility_tol))
    if len(vis) == 0:
        return none
    uv, _ = project(camera, P, index.X[vis])
    q = desc_M128.astype(np.float32)
    q /= np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-6)
    cand = cKDTree(uv).query_ball_point(kp_M2, cfg.guided_radius * max(camera.width, camera.height))
    C = -P[:, :3].T @ P[:, 3]
    qi, mi, sc = [], [], []
    for i, c in enumerate(cand):
        if not c:
            continue
        rows = vis[np.asarray(c)]
        d = np.sqrt(np.maximum(2 - 2 * (index.D[rows] @ q[i]), 0))
        o = np.argsort(d)
        best = rows[o[0]]
        score = 1.0
        if len(o) > 1:
            second = rows[o[1]]
            ratio = d[o[0]] / max(d[o[1]], 1e-9)
            same = np.linalg.norm(index.X[best] - index.X[second]) <= 0.02 * np.linalg.norm(index.X[best] - C)
            if ratio >= cfg.ratio and not same:
                continue
            score = 1.0 - ratio
        qi.append(i)
        mi.append(best)
        sc.append(score)
    return np.asarray(qi, np.int64), np.asarray(mi, np.int64), np.asarray(sc, np.float32)


def query_features(rgb_HW3: np.ndarray, cfg: RenderMatchConfig, sift) -> tuple[np.ndarray, np.ndarray, float]:
    """(keypoints in original pixels (M, 2), descriptors (M, 128), scale: original pixels per SIFT pixel)."""
    import cv2

    h, w = rgb_HW3.shape[:2]
    s = min(1.0, cfg.max_query_side / max(w, h))
    img = rgb_HW3
    if s < 1:
        img = cv2.resize(rgb_HW3, (max(1, int(round(w * s))), max(1, int(round(h * s)))), interpolation=cv2.INTER_AREA)
    kp, desc = sift.detect(img)
    sx, sy = w / img.shape[1], h / img.shape[0]
    return kp * np.array([sx, sy], np.float32), desc, max(sx, sy)


def match_run(cfg: RenderMatchConfig, render_map: str | Path, queries: dict, images: str | Path,
              output: str | Path, overwrite: bool = False, shard: tuple[int, int] | None = None,
              progress: Callable[[int, int], None] | None = None, prior: str | Path | None = None,
              prior_scene: str | Path | None = None) -> Path:
    """Match every query (``{name: pycolmap.Camera}``) to the render map; writes matches.h5 (module docstring).
    With ``prior`` (a poses.h5 of these queries) and ``prior_scene`` (the 3DGS): guided matching around each prior
    pose (:func:`guided_features`); a query with no prior pose is matched as without one (attribute ``guided``)."""
    from .artifacts import BatchWriter, file_input
    from .geometry import camera_to_text
    from .images import read_query
    from .match import queries_input, select_shard
    from .matchers.sift import SiftMatcher

    output, images = Path(output), Path(images)
    m = load_map(render_map)
    index = MapIndex(m)
    sift = SiftMatcher(max_keypoints=cfg.max_keypoints, contrast=m["config"].get("sift_contrast", SIFT_CONTRAST))
    names = select_shard(list(queries), shard)
    inputs = {"render_map": file_input(render_map),
              "queries": queries_input(queries, names)}
    config = {**cfg.to_json(), "matcher": "render_map", "map": m["config"], "guided": prior is not None}
    priors = {}
    if prior is not None:
        from .match import _load_prior
        from .raster import render

        priors, gaussians = _load_prior(prior, prior_scene, m["scene_id"], inputs)
    with BatchWriter(output, "matches", config=config, inputs=inputs, scene_id=m["scene_id"],
                     overwrite=overwrite) as writer:
        todo = [n for n in names if n not in writer.done]
        for done, name in enumerate(todo, 1):
            cam = queries[name]
            rgb = read_query(images / name, cam, cfg.max_image_pixels)
            h, w = rgb.shape[:2]
            kp, desc, scale = query_features(rgb, cfg, sift)
            P = priors.get(name)
            if P is not None:
                qi, mi, sc = guided_features(index, kp, desc, cam, P, render(gaussians, cam, P).depth_HW, cfg)
                top = np.zeros(0, np.int64)
            else:
                qi, mi, sc, top = match_features(index, desc, cfg)
            order = np.argsort(-sc, kind="stable")
            qi, mi, sc = qi[order], mi[order], sc[order]
            attrs = {"camera": camera_to_text(cam), "image_size": [w, h],
                     "pixel_error": SIFT_PIXEL_ERROR * scale, "retrieved_views": top.tolist()}
            if prior is not None:
                attrs["guided"] = P is not None
            if len(kp) < MIN_FEATURES or len(qi) < MIN_FEATURES:
                where = "around the prior pose" if P is not None else f"to the {len(top)} map views it retrieved"
                attrs["reason"] = (f"too few features: {len(kp)} SIFT keypoints in the query, {len(qi)} matched "
                                   f"{where} (the map holds {len(index.D)} points)")
            writer.add(name, {"keypoints": kp[qi].reshape(-1, 2).astype(np.float32),
                              "points3D": index.X[mi].reshape(-1, 3).astype(np.float32),
                              "scores": sc.astype(np.float32), "point_ids": mi.astype(np.int64)}, attrs)
            if progress:
                progress(done, len(todo))
    return output

