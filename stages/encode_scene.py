"""Stage ``encode-scene``: scene.h5 + model -> scene_feats.h5 (the query-independent scene encoding).

Computed once per (scene, model) and cached: ``/points (N_g, 3)`` are the encoder's last-stage points Q and
``/features (N_g, C_c)`` their features F_s. The chosen voxel sizes, radii and the positional-encoding frame
(robust centre and extent) are stored as attributes, so that nothing assumes metres (a model of the adaptive
point layout gives each point its own size; the attributes then hold each stage's median).

A scene with more Gaussians than the model takes is encoded as ``samples`` subsamples (seeds ``seed``,
``seed + 1``, ...), stored one after the other in the same datasets: attribute ``sample_sizes (K,)`` says how
many rows each has, and the frame (``pe_centre (K, 3)``, ``pe_extent (K,)``) and the voxel sizes and radii
(``(K, L)``) are per sample. ``match`` matches a query against each and pools the matches into one PnP
(EXPERIMENTS.md, H-PS: pooled samples are ahead of one; H-S2: two level with four, at half the cost a query).
Files written before this had one sample and the frame as ``(3,)`` and a scalar; they are read as one sample.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .artifacts import is_up_to_date, open_h5, read_meta, write_h5
from .errors import InputError


@dataclass(frozen=True)
class EncodeConfig:
    seed: int = 0          # the subsample to the model's num_gaussians (the first of them)
    samples: int = 2       # subsamples encoded (one when the scene has no more Gaussians than the model takes; H-PS, H-S2)
    device: str = "auto"

    def __post_init__(self):
        if self.samples < 1:
            raise InputError(f"--samples {self.samples} must be at least 1")

    def to_json(self) -> dict:
        d = asdict(self)
        d.pop("device")  # does not change the result beyond float rounding
        return d


def run(config: EncodeConfig, scene_h5: str | Path, model: str | Path, output: str | Path,
        overwrite: bool = False, reuse: str | Path | None = None) -> Path:
    """Encode ``scene_h5`` with ``model`` into ``output`` (cached). ``reuse``: a scene_feats.h5 of the same scene,
    model and first seed with fewer samples, whose samples are taken as they are instead of encoded again (the
    retry's four samples start with ``localize``'s two)."""
    import torch

    from .devices import resolve_device
    from .nets.model import prepare_scene
    from .nets.weights import load_inference_model
    from .prep_gs import load_scene

    output = Path(output)
    g, meta = load_scene(scene_h5)
    device = resolve_device(config.device)
    net, model_id = load_inference_model(model, device)
    inputs = {"scene": {"path": str(Path(scene_h5).resolve()), "scene_id": meta["scene_id"]},
              "model": {"path": str(Path(model).resolve()), "model_id": model_id}}
    cfg_json = {**config.to_json(), "model": net.cfg.to_json()}
    if not overwrite and is_up_to_date(output, "scene_features", cfg_json, inputs):
        return output
    if len(g) < 16:
        raise InputError(f"scene has only {len(g)} Gaussians; the encoder needs at least 16", scene_h5)
    notes = []
    prep_min = meta["gaussians"].get("min_opacity")
    if prep_min is not None and abs(prep_min - net.cfg.min_opacity) > 1e-9:
        notes.append(f"scene filtered at opacity >= {prep_min}, the model was trained at >= {net.cfg.min_opacity}")
    samples = config.samples
    if samples > 1 and len(g) <= net.cfg.num_gaussians:
        samples = 1  # every subsample would be the whole scene
        notes.append(f"one sample, not {config.samples}: the scene has no more Gaussians than the model takes "
                     f"({len(g):,} <= {net.cfg.num_gaussians:,})")
    points, feats, anchors, frames = _reused(reuse, inputs, config, samples) if reuse is not None else ([], [], [], [])
    for k in range(len(points), samples):
        scene = prepare_scene(g, net.cfg, seed=config.seed + k)
        with torch.no_grad():
            p, f, a = net.encode_scene(scene)
        frames.append((len(scene.features_NF), scene.pyramid.voxels, scene.pyramid.radii, scene.centre_3, scene.extent))
        points.append(p.cpu().numpy().astype(np.float32))
        feats.append(f.cpu().numpy().astype(np.float32))
        if a is not None:
            anchors.append(a.cpu().numpy().astype(np.float32))

    def fill(f):
        f.create_dataset("points", data=np.concatenate(points))
        f.create_dataset("features", data=np.concatenate(feats))
        if anchors:  # the fine level's per-point anchor features (fine_query="anchor")
            f.create_dataset("anchor_features", data=np.concatenate(anchors))
        a = f.attrs
        a["num_gaussians_used"] = frames[0][0]
        a["num_points"] = sum(len(p) for p in points)
        a["sample_sizes"] = np.array([len(p) for p in points], np.int64)
        for i, key in enumerate(("voxels", "radii", "pe_centre", "pe_extent"), 1):
            a[key] = np.array([fr[i] for fr in frames], np.float64)
        a["notes"] = "; ".join(notes)

    write_h5(output, "scene_features", config=cfg_json, inputs=inputs, scene_id=meta["scene_id"], fill=fill,
             model_id=model_id)
    return output


def _reused(path: str | Path, inputs: dict, config: EncodeConfig, samples: int) -> tuple[list, list, list, list]:
    """The samples of another scene_feats.h5 of the same scene, model, device-independent config and first seed, as
    (points, features, anchor features, frames) lists; empty lists when it is not one (nothing is reused)."""
    import h5py

    from .artifacts import read_meta

    path = Path(path)
    if not (path.is_file() and h5py.is_hdf5(path)):
        return [], [], [], []
    with h5py.File(path, "r") as f:
        meta = read_meta(f)
        cfg = meta.get("config", {})
        same = (str(f.attrs.get("format", "")) == "scene_features"
                and meta.get("inputs", {}).get("scene", {}).get("scene_id") == inputs["scene"]["scene_id"]
                and meta.get("inputs", {}).get("scene", {}).get("path") == inputs["scene"]["path"]
                and meta.get("model_id") == inputs["model"]["model_id"] and cfg.get("seed") == config.seed)
        if not same:
            return [], [], [], []
        sizes, centre, extent = _samples(f, path)
        n = min(len(sizes), samples)
        ends = np.cumsum(sizes)
        starts = ends - sizes
        a = f.attrs
        used = int(a["num_gaussians_used"])
        pts, fts = f["points"][...], f["features"][...]
        anc = f["anchor_features"][...] if "anchor_features" in f else None
        return ([pts[starts[k]:ends[k]] for k in range(n)], [fts[starts[k]:ends[k]] for k in range(n)],
                [] if anc is None else [anc[starts[k]:ends[k]] for k in range(n)],
                [(used, a["voxels"][k], a["radii"][k], centre[k], float(extent[k])) for k in range(n)])


def _samples(f, path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """sample_sizes (K,), pe_centre (K, 3), pe_extent (K,) of an open file (one sample in files that predate them)."""
    n = int(f["points"].shape[0])
    sizes = np.asarray(f.attrs.get("sample_sizes", [n]), np.int64).reshape(-1)
    centre = np.asarray(f.attrs["pe_centre"], np.float64).reshape(-1, 3)
    extent = np.asarray(f.attrs["pe_extent"], np.float64).reshape(-1)
    if sizes.sum() != n or len(centre) != len(sizes) or len(extent) != len(sizes) or (sizes < 1).any():
        raise InputError(f"sample_sizes {sizes.tolist()}, pe_centre {centre.shape} and pe_extent {extent.shape} do "
                         f"not describe its {n} points", path)
    return sizes, centre, extent


def load_features(path: str | Path, scene_id: str | None = None) -> dict:
    """points (S, 3), features (S, C), anchor_features (S, C_1) or None, the samples' row counts
    ``sample_sizes (K,)`` and frames ``pe_centre (K, 3)``, ``pe_extent (K,)``, scene_id, model_id, model config,
    and ``encoding``: the rest of encode-scene's config (seed, samples)."""
    with open_h5(path, "scene_features", scene_id=scene_id) as f:
        meta = read_meta(f)
        if "model_id" not in meta:
            raise InputError("scene_features file has no model_id", path)
        anchor = f["anchor_features"][...] if "anchor_features" in f else None
        sizes, centre, extent = _samples(f, path)
        return dict(points=f["points"][...], features=f["features"][...], anchor_features=anchor,
                    sample_sizes=sizes, pe_centre=centre, pe_extent=extent, scene_id=meta["scene_id"],
                    model_id=meta["model_id"], model=meta["config"]["model"], num_points=int(f.attrs["num_points"]),
                    encoding={k: v for k, v in meta["config"].items() if k != "model"})


def summary(path: str | Path) -> dict:
    with open_h5(path, "scene_features") as f:
        meta = read_meta(f)
        sizes, _, extent = _samples(f, path)
        voxels = np.asarray(f.attrs["voxels"], np.float64).reshape(len(sizes), -1)
        return {"output": str(path), "scene_id": meta["scene_id"], "model_id": meta["model_id"],
                "num_points": int(f.attrs["num_points"]), "samples": len(sizes), "sample_sizes": sizes.tolist(),
                "feature_dim": int(f["features"].shape[1]),
                "num_gaussians_used": int(f.attrs["num_gaussians_used"]),
                "voxels": voxels[0].tolist(), "pe_extent": float(extent[0]),
                "notes": str(f.attrs.get("notes", ""))}
