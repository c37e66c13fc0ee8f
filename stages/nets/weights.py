"""Model checkpoints: weights in safetensors, the model config in JSON beside them. Never a pickle."""
from __future__ import annotations

import json
from pathlib import Path

from ..errors import InputError
from .config import ModelConfig

FORMAT = "gsvisloc-model"


def checkpoint_paths(path: str | Path) -> tuple[Path, Path]:
    """``x.safetensors`` or ``x.json`` or a folder holding ``model.safetensors`` -> (weights, config)."""
    p = Path(path)
    if p.is_dir():
        p = p / "model.safetensors"
    if p.suffix == ".json":
        p = p.with_suffix(".safetensors")
    return p, p.with_suffix(".json")


def save_model(model, path: str | Path, extra: dict | None = None) -> Path:
    from safetensors.torch import save_file

    from ..artifacts.atomic import atomic_path

    weights, cfg_path = checkpoint_paths(path)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    with atomic_path(weights) as tmp:
        save_file(state, str(tmp), metadata={"format": FORMAT})
    with atomic_path(cfg_path) as tmp:
        tmp.write_text(json.dumps({"format": FORMAT, "version": 1, "model": model.cfg.to_json(), **(extra or {})},
                                  indent=2, sort_keys=True))
    return weights


def load_model(path: str | Path, device: str = "cpu"):
    """(model in eval mode, model_id = sha256 of the weights file). Config and weights must agree exactly."""
    import torch
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from ..artifacts import sha256_file
    from .model import GSVisLoc

    weights, cfg_path = checkpoint_paths(path)
    for p in (weights, cfg_path):
        if not p.is_file():
            raise InputError("model checkpoint file not found (expected NAME.safetensors with NAME.json)", p)
    try:
        meta = json.loads(cfg_path.read_text())
        if meta.get("format") != FORMAT:
            raise ValueError(f"format is {meta.get('format')!r}, not {FORMAT!r}")
        cfg = ModelConfig.from_json(meta["model"])
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(f"bad model config ({e})", cfg_path) from None
    try:
        state = load_file(str(weights))
    except (SafetensorError, OSError) as e:
        raise InputError(f"not a safetensors file ({e})", weights) from None
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # random backbone init is replaced by the checkpoint right away
        model = GSVisLoc(cfg)
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = [k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape)]
    if missing or unexpected or wrong:
        detail = (f"{len(missing)} missing (e.g. {missing[:1]}), {len(unexpected)} unexpected (e.g. {unexpected[:1]}), "
                  f"{len(wrong)} of the wrong shape (e.g. {sorted(wrong)[:1]})")
        raise InputError(f"weights do not fit the config in {cfg_path.name}: {detail}", weights)
    model.load_state_dict(state)
    return model.to(torch.device(device)).eval(), sha256_file(weights)
