"""Stage ``match``: query images + an encoded scene -> matches.h5 (pixel-level 3D-2D correspondences).

Per query group: ``keypoints (M, 2)`` float32 in original-image pixels (pixel centres at +0.5),
``points3D (M, 3)`` float32 scene coordinates, ``scores (M,)`` coarse confidence (matches sorted by it,
highest first), ``point_ids (M,)`` rows of scene_feats' /points, ``variance (M,)`` of the fine heatmap (total
variance in original pixels squared: each axis's variance scaled by its own resize factor squared), and the
attribute ``camera`` (``MODEL W H params...``). The network's resize is undone before anything is written.
A scene encoded as several subsamples (encode_scene) is matched against each; the matches are pooled, sorted by
score, and their ``point_ids`` index the concatenated rows.

Guided matching (``prior``: a poses.h5 of these queries, ``prior_scene``: the 3DGS): a query with a prior pose is
matched again around it. The full 3DGS's z-depth is rendered at the prior; each scene point it shows there (the
visibility test of ``pnp --scene``) is projected into the network image, and its coarse match is the cell it falls
in, whatever the mutual nearest neighbours say; the fine level then places the point in that cell's window, from the
image (a prior a cell off is still placed where the image shows the point: the window reaches half of each
neighbour). ``scores`` is the dual-softmax confidence of the pair. No pixels are rendered or matched but the
network's (GS-CPR's rendering is ``refine``). A query whose prior failed, or at whose prior the 3DGS shows none of
the points, is matched as without one; the query's attribute ``guided`` says which. A prior far off is confirmed,
not corrected: the points are placed near where it projects them, so a gross failure gets many "inliers" at the
wrong pose (EXPERIMENTS.md, H-GM; the probe: scripts/research/guided_probe.py).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import InputError
from .images import DEFAULT_MAX_PIXELS
from .pnp import VISIBILITY_SIDE, VISIBILITY_TOL


@dataclass(frozen=True)
class MatchConfig:
    threshold: float | None = None      # theta_c; None: the model's (paper 0.3)
    image_width: int | None = None      # network input size; None: the model's (paper 480x480)
    image_height: int | None = None
    device: str = "auto"
    max_image_pixels: int = DEFAULT_MAX_PIXELS  # larger query images are refused (0: no limit)
    fine_readout: str | None = None     # mean | peak; None: the model's
    guided: bool = False                # matched around the prior poses (module docstring; set by run's prior)
    visibility_tol: float = VISIBILITY_TOL  # guided: relative depth tolerance of the visibility test (pnp's)
    visibility_side: int = VISIBILITY_SIDE  # guided: long side of that test's depth render (pnp's)

    def __post_init__(self):
        if self.fine_readout not in (None, "mean", "peak"):
            raise InputError(f"--fine-readout {self.fine_readout!r}: expected mean or peak")

    def to_json(self) -> dict:
        d = asdict(self)
        d.pop("device")
        d.pop("max_image_pixels")  # does not change the result
        if d["fine_readout"] is None:
            d.pop("fine_readout")  # the model's, which the recorded model config holds: artifacts stay as before
        if not d["guided"]:
            d.pop("guided")
            d.pop("visibility_tol")
            d.pop("visibility_side")
        return d


ALIGN_CACHE_BYTES = 1 << 30  # kept for the guided match and the retry (about 15 MB a query with the cpu preset)


class AlignCache:
    """What a query's match computed that a later match of it in this process needs again (the same inputs give the
    same tensors): its image encoding, its alignments (``net.align``'s output) against each scene sample, which the
    guided match reuses (it only changes the coarse pairs), and its plain matches against each sample, which the
    retry reuses for the samples it shares with the first encoding. Filled up to ``max_bytes``: the queries after
    that are computed again."""

    def __init__(self, max_bytes: int = ALIGN_CACHE_BYTES):
        self.max_bytes, self.bytes, self.items = max_bytes, 0, {}

    def get(self, key):
        return self.items.get(key)

    def clear(self) -> None:
        self.bytes, self.items = 0, {}

    def put(self, key, aligned: tuple) -> None:
        import torch

        if key in self.items:
            return
        n = sum(t.numel() * t.element_size() if isinstance(t, torch.Tensor) else t.nbytes
                for t in aligned if isinstance(t, (torch.Tensor, np.ndarray)))
        if self.bytes + n <= self.max_bytes:
            self.items[key] = aligned
            self.bytes += n


ALIGNED = AlignCache()


def _sample_key(sf: dict, k: int, a: int, b: int) -> bytes:
    """A scene sample's identity by its content (the same sample in scene_feats.h5 and scene_feats_retry.h5 is one)."""
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    for arr in (sf["points"][a:b], sf["features"][a:b], sf["pe_centre"][k], sf["pe_extent"][k:k + 1]):
        h.update(np.ascontiguousarray(arr).data)
    return h.digest()


def _file_key(path: Path) -> tuple:
    st = path.stat()
    return str(path.resolve()), st.st_mtime_ns, st.st_size


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``K/N`` (0 <= K < N) -> (K, N): this run takes every N-th query by sorted name, starting at K."""
    if not text:
        return None
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise InputError(f"--shard {text!r}: expected K/N with integers, e.g. 0/4") from None
    if not (n >= 1 and 0 <= k < n):
        raise InputError(f"--shard {text!r}: need 0 <= K < N")
    return k, n


def select_shard(names: list[str], shard: tuple[int, int] | None) -> list[str]:
    names = sorted(names)
    return names if shard is None else names[shard[0]::shard[1]]


def resolve_scene_features(scene: str | Path, model: str | Path, cache_dir: Path, stem: str, model_id: str,
                           device: str, overwrite: bool = False, samples: int | None = None) -> Path:
    """A scene_feats.h5 for ``scene`` (.ply / .splat / INRIA folder / scene.h5 / scene_feats.h5), running
    prep-gs and encode-scene into ``cache_dir`` when given raw inputs (``samples`` subsamples; None: encode-scene's
    default)."""
    import h5py

    from . import encode_scene, prep_gs
    from .nets.weights import read_model_json

    scene = Path(scene)
    fmt = None
    if scene.is_file() and h5py.is_hdf5(scene):
        with h5py.File(scene, "r") as f:
            fmt = f.attrs.get("format")
            fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
        if fmt not in ("scene", "scene_features"):
            raise InputError(f"is a {fmt or 'non-gsvisloc'} HDF5 file; --scene takes a 3DGS .ply, scene.h5 or "
                             "scene_feats.h5", scene)
    if fmt == "scene_features":
        feats = encode_scene.load_features(scene)
        if feats["model_id"] != model_id:
            raise InputError("was encoded with another model than --model; rerun encode-scene or pass scene.h5",
                             scene)
        return scene
    scene_h5 = scene
    if fmt is None:  # a raw 3DGS: prep-gs with the opacity filter the model was trained with
        cfg = read_model_json(model)
        scene_h5 = cache_dir / f"{stem}_scene.h5"
        prep_gs.run(prep_gs.PrepConfig(min_opacity=cfg.get("min_opacity", 0.9), max_gaussians=100_000), scene, scene_h5,
                    overwrite=overwrite)
    out = cache_dir / f"{stem}_scene_feats.h5"
    enc = encode_scene.EncodeConfig(device=device, samples=samples or encode_scene.EncodeConfig.samples)
    return encode_scene.run(enc, scene_h5, model, out, overwrite=overwrite)


def run(config: MatchConfig, scene: str | Path, queries: dict, images: str | Path, model: str | Path,
        output: str | Path, overwrite: bool = False, shard: tuple[int, int] | None = None,
        progress: Callable[[int, int], None] | None = None, scene_samples: int | None = None,
        prior: str | Path | None = None, prior_scene: str | Path | None = None) -> Path:
    """Match every query (``{name: pycolmap.Camera}``, images under ``images``) against the scene (a .ply or
    scene.h5 is encoded first, as ``scene_samples`` subsamples; None: encode-scene's default). With ``prior``
    (a poses.h5) and ``prior_scene`` (the 3DGS the scene was made from): guided matching (module docstring)."""
    from dataclasses import replace

    import torch

    from .artifacts import BatchWriter
    from .devices import resolve_device
    from .encode_scene import load_features
    from .geometry import camera_to_text
    from .images import read_query
    from .nets.weights import load_inference_model

    output, images = Path(output), Path(images)
    device = resolve_device(config.device)
    net, model_id = load_inference_model(model, device)
    if net.fine is not None:  # the shared model keeps no earlier call's choice
        net.fine.readout = config.fine_readout or net.cfg.fine_readout
    feats_path = resolve_scene_features(scene, model, output.parent, output.stem, model_id, config.device,
                                        samples=scene_samples)
    sf = load_features(feats_path)
    W = config.image_width or net.cfg.image_width
    H = config.image_height or net.cfg.image_height
    if W % 8 or H % 8:
        raise InputError(f"network image size {W}x{H} must be a multiple of 8")
    names = select_shard(list(queries), shard)
    config = replace(config, guided=prior is not None)
    cfg_json = {**config.to_json(), "model": net.cfg.to_json()}
    inputs = {"scene_features": {"path": str(feats_path.resolve()), "scene_id": sf["scene_id"],
                                 "model_id": sf["model_id"], "encoding": sf["encoding"],
                                 "sample_sizes": sf["sample_sizes"].tolist()},
              "queries": queries_input(queries, names)}
    priors, gaussians = {}, None
    if prior is not None:
        from .pnp import visible_points

        priors, gaussians = _load_prior(prior, prior_scene, sf["scene_id"], inputs)
    if net.uses_anchor_features and sf["anchor_features"] is None:
        raise InputError("has no anchor_features, which this model's fine level needs; rerun encode-scene", feats_path)
    samples = []  # per subsample: (first row, points, features, PE centre, PE extent, anchor features or None)
    ends = np.cumsum(sf["sample_sizes"])
    sample_keys = []  # each sample's content key in the alignment cache
    for k, (a, b) in enumerate(zip(ends - sf["sample_sizes"], ends)):
        sample_keys.append(_sample_key(sf, k, a, b))
        samples.append((int(a), torch.as_tensor(sf["points"][a:b], device=device),
                        torch.as_tensor(sf["features"][a:b], device=device),
                        torch.as_tensor(sf["pe_centre"][k], dtype=torch.float32, device=device),
                        float(sf["pe_extent"][k]),
                        None if sf["anchor_features"] is None else torch.as_tensor(sf["anchor_features"][a:b],
                                                                                   device=device)))
    with BatchWriter(output, "matches", config=cfg_json, inputs=inputs, scene_id=sf["scene_id"],
                     model_id=model_id, overwrite=overwrite) as writer:
        todo = [n for n in names if n not in writer.done]
        for done, name in enumerate(todo, 1):
            cam = queries[name]
            rgb = read_query(images / name, cam, config.max_image_pixels)
            h, w = rgb.shape[:2]
            x = _to_tensor(rgb, W, H, device)
            parts = []
            P = priors.get(name)
            pairs = [None] * len(samples)
            if P is not None:
                seen = visible_points(gaussians, cam, P, sf["points"], config.visibility_tol, config.visibility_side)
                pairs = [guided_pairs(sf["points"][a:b], cam, P, seen[a:b], (W, H), device)
                         for a, b in zip(ends - sf["sample_sizes"], ends)]
                if not any(len(j) for _, j in pairs):  # the prior shows none of the points: matched as without it
                    P, pairs = None, [None] * len(samples)
            qkey = (model_id, _file_key(images / name), camera_to_text(cam), W, H, str(device))
            plain_key = ("matches", config.threshold, net.fine.readout if net.fine is not None else None)
            with torch.no_grad():
                encoded = ALIGNED.get(qkey)  # once per query, whatever the number of scene samples
                for (first, points, feats, centre, extent, anchor), pr, skey in zip(samples, pairs, sample_keys):
                    found = ALIGNED.get((*qkey, skey, *plain_key)) if pr is None else None
                    if found is None:
                        aligned = ALIGNED.get((*qkey, skey))
                        if aligned is None:
                            if encoded is None:
                                encoded = net.image_encoder(x)
                                ALIGNED.put(qkey, encoded)
                            tokens = ALIGNED.get((model_id, str(device), skey))  # the scene's part, any query
                            if tokens is None:
                                tokens = (net.scene_tokens(points, feats, centre, extent),)
                                ALIGNED.put((model_id, str(device), skey), tokens)
                            aligned = net.align(x, points, feats, centre, extent, encoded, scene_tokens=tokens[0])
                            ALIGNED.put((*qkey, skey), aligned)
                        out = net.match_aligned(aligned, points, threshold=config.threshold, anchor_SA=anchor,
                                                pairs=pr)
                        found = (out["xy"].cpu().numpy(), out["points3d"].cpu().numpy(), out["mconf"].cpu().numpy(),
                                 out["j"].cpu().numpy(), out["var"].cpu().numpy())
                        if pr is None:
                            ALIGNED.put((*qkey, skey, *plain_key), found)
                    xy, X, score, j, var = found
                    parts.append((xy, X, score, j + first, var))
            xy, X, score, ids, var = (np.concatenate(c) for c in zip(*parts))
            order = np.argsort(-score, kind="stable")  # pooled over the samples, highest score first
            sx, sy = w / W, h / H  # network pixels -> original pixels (edges at integers in both)
            writer.add(name, {
                "keypoints": (xy[order] * np.array([sx, sy])).astype(np.float32),
                "points3D": X[order].astype(np.float32),
                "scores": score[order].astype(np.float32),
                "point_ids": ids[order].astype(np.int64),
                "variance": (var[order] @ np.array([sx * sx, sy * sy])).astype(np.float32),
            }, {"camera": camera_to_text(cam), "image_size": [w, h], "network_size": [W, H],
                **({"guided": P is not None} if config.guided else {})})
            if progress:
                progress(done, len(todo))
    return output


def queries_input(queries: dict, names: list[str]) -> dict:
    """The ``queries`` entry of a matches file's inputs: how many of ``queries`` it matched, and a digest of their
    names and cameras."""
    from .geometry import camera_to_text

    return {"count": len(names), "sha256": hashlib.sha256(
        "".join(f"{n} {camera_to_text(queries[n])}\n" for n in names).encode()).hexdigest()}


def _load_prior(prior: str | Path, prior_scene: str | Path | None, scene_id: str, inputs: dict):
    """({name: cam_from_world (3, 4)} of the prior's localized queries, the full 3DGS) for guided matching; the
    prior and the 3DGS must be of this scene (their scene_id)."""
    from .artifacts import file_input, id_algorithm, open_h5, scene_digest
    from .gaussians import load_gaussians_shared, resolve_scene_path
    from .pnp import read_results

    if prior_scene is None:
        raise InputError("guided matching (--prior) needs the 3DGS itself (a .ply, .splat or INRIA folder) for its "
                         "depth renders: give it as --scene or --prior-scene")
    with open_h5(prior, "poses") as f:
        if str(f.attrs["scene_id"]) != scene_id:
            raise InputError(f"is a poses file of another scene (scene_id {str(f.attrs['scene_id'])[:16]}...)",
                             prior)
    src = resolve_scene_path(prior_scene)
    if scene_digest(src, id_algorithm(scene_id)) != scene_id:
        raise InputError(f"is not the scene these matches are made against (their scene_id is {scene_id[:16]}...)",
                         src)
    inputs["prior"] = file_input(prior)
    inputs["prior_scene"] = file_input(src, scene_id)
    priors = {n: r["cam_from_world"] for n, r in read_results(prior).items() if r["success"]}
    return priors, load_gaussians_shared(src)


def guided_pairs(points_S3: np.ndarray, camera, cam_from_world_34: np.ndarray, visible_S: np.ndarray,
                 net_wh: tuple[int, int], device="cpu") -> tuple["torch.Tensor", "torch.Tensor"]:
    """(cells i, points j) of guided matching: every point that the 3DGS shows at the prior ``cam_from_world``
    (``visible_S``: :func:`stages.pnp.visible_points`), and the coarse cell of the network image its projection
    falls in."""
    import torch

    from .geometry.cameras import project

    j = np.flatnonzero(visible_S)
    (W, H), wc, hc = net_wh, net_wh[0] // 8, net_wh[1] // 8
    uv, _ = project(camera, np.asarray(cam_from_world_34, np.float64), np.asarray(points_S3, np.float64)[j])
    cx = np.clip(np.floor(uv[:, 0] * W / camera.width / 8), 0, wc - 1).astype(np.int64)
    cy = np.clip(np.floor(uv[:, 1] * H / camera.height / 8), 0, hc - 1).astype(np.int64)
    return torch.as_tensor(cy * wc + cx, device=device), torch.as_tensor(j, dtype=torch.int64, device=device)


def _to_tensor(rgb_HW3: np.ndarray, W: int, H: int, device) -> "torch.Tensor":
    import cv2
    import torch

    interp = cv2.INTER_AREA if rgb_HW3.shape[1] > W else cv2.INTER_LINEAR
    img = cv2.resize(rgb_HW3, (W, H), interpolation=interp)
    return torch.from_numpy(img).to(device).permute(2, 0, 1)[None].float() / 255.0  # (1, 3, H, W)


def summary(path: str | Path) -> dict:
    from .artifacts import open_h5, query_names

    with open_h5(path, "matches") as f:
        names = query_names(f)
        counts = {n: int(f[n]["keypoints"].shape[0]) for n in names}
        return {"output": str(path), "scene_id": str(f.attrs["scene_id"]), "model_id": str(f.attrs.get("model_id", "")),
                "num_queries": len(names), "matches_per_query": counts,
                "median_matches": float(np.median(list(counts.values()))) if counts else 0.0}
