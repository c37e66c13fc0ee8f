"""Stage ``encode-scene``: scene.h5 + model -> scene_feats.h5 (the query-independent scene encoding).

Computed once per (scene, model) and cached: ``/points (N_g, 3)`` are the encoder's last-stage points Q and
``/features (N_g, C_c)`` their features F_s. The chosen voxel sizes, radii and the positional-encoding frame
(robust centre and extent) are stored as attributes, so that nothing assumes metres.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .artifacts import is_up_to_date, open_h5, read_meta, write_h5
from .errors import InputError


@dataclass(frozen=True)
class EncodeConfig:
    seed: int = 0          # the subsample to the model's num_gaussians
    device: str = "auto"

    def to_json(self) -> dict:
        d = asdict(self)
        d.pop("device")  # does not change the result beyond float rounding
        return d


def run(config: EncodeConfig, scene_h5: str | Path, model: str | Path, output: str | Path,
        overwrite: bool = False) -> Path:
    import torch

    from .devices import resolve_device
    from .nets.model import prepare_scene
    from .nets.weights import load_model
    from .prep_gs import load_scene

    output = Path(output)
    g, meta = load_scene(scene_h5)
    device = resolve_device(config.device)
    net, model_id = load_model(model, device)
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
    scene = prepare_scene(g, net.cfg, seed=config.seed)
    with torch.no_grad():
        points, feats, anchor = net.encode_scene(scene)
    points, feats = points.cpu().numpy().astype(np.float32), feats.cpu().numpy().astype(np.float32)

    def fill(f):
        f.create_dataset("points", data=points)
        f.create_dataset("features", data=feats)
        if anchor is not None:  # the fine level's per-point anchor features (fine_query="anchor")
            f.create_dataset("anchor_features", data=anchor.cpu().numpy().astype(np.float32))
        a = f.attrs
        a["num_gaussians_used"] = len(scene.features_NF)
        a["num_points"] = len(points)
        a["voxels"] = np.asarray(scene.pyramid.voxels)
        a["radii"] = np.asarray(scene.pyramid.radii)
        a["pe_centre"] = scene.centre_3.astype(np.float64)
        a["pe_extent"] = scene.extent
        a["notes"] = "; ".join(notes)

    write_h5(output, "scene_features", config=cfg_json, inputs=inputs, scene_id=meta["scene_id"], fill=fill,
             model_id=model_id)
    return output


def load_features(path: str | Path, scene_id: str | None = None) -> dict:
    """points (S, 3), features (S, C), anchor_features (S, C_1) or None, pe_centre, pe_extent, scene_id,
    model_id, model config."""
    with open_h5(path, "scene_features", scene_id=scene_id) as f:
        meta = read_meta(f)
        if "model_id" not in meta:
            raise InputError("scene_features file has no model_id", path)
        anchor = f["anchor_features"][...] if "anchor_features" in f else None
        return dict(points=f["points"][...], features=f["features"][...], anchor_features=anchor,
                    pe_centre=f.attrs["pe_centre"][...],
                    pe_extent=float(f.attrs["pe_extent"]), scene_id=meta["scene_id"], model_id=meta["model_id"],
                    model=meta["config"]["model"], num_points=int(f.attrs["num_points"]))


def summary(path: str | Path) -> dict:
    with open_h5(path, "scene_features") as f:
        meta = read_meta(f)
        return {"output": str(path), "scene_id": meta["scene_id"], "model_id": meta["model_id"],
                "num_points": int(f.attrs["num_points"]), "feature_dim": int(f["features"].shape[1]),
                "num_gaussians_used": int(f.attrs["num_gaussians_used"]),
                "voxels": f.attrs["voxels"].tolist(), "pe_extent": float(f.attrs["pe_extent"]),
                "notes": str(f.attrs.get("notes", ""))}
