"""Model checkpoints: weights in safetensors, the model config in JSON beside them. Never a pickle.

Unpickling runs whatever code the file names, so a checkpoint from elsewhere must never be unpickled:
weights are read by ``safetensors`` only (a JSON header and raw tensor bytes), and a PyTorch pickle or zip
checkpoint is recognised by its first bytes and refused with a hint, before anything parses it.
"""
from __future__ import annotations

import json
from pathlib import Path

from ..errors import InputError
from .config import ModelConfig

FORMAT = "gsvisloc-model"
PICKLE_HINT = ("gsvisloc loads safetensors only and never unpickles a checkpoint (unpickling can run code); "
               "convert it where you trust it: safetensors.torch.save_file(torch.load(f, weights_only=True), out)")


def sniff_weights(path: Path) -> None:
    """Refuse a file that is not safetensors from its first bytes; a pickle (torch.save) gets a hint."""
    try:
        with open(path, "rb") as f:
            head = f.read(16)
    except OSError as e:
        raise InputError(f"cannot read ({e.strerror})", path) from None
    if head.startswith(b"PK\x03\x04"):
        raise InputError(f"is a PyTorch zip/pickle checkpoint (torch.save), not safetensors; {PICKLE_HINT}", path)
    if len(head) >= 2 and head[0] == 0x80 and 2 <= head[1] <= 5:
        raise InputError(f"is a Python pickle, not safetensors; {PICKLE_HINT}", path)
    # safetensors: an 8-byte little-endian header length, then a JSON object
    if len(head) < 9 or head[8:9] != b"{" or int.from_bytes(head[:8], "little") > path.stat().st_size:
        raise InputError("not a safetensors file (no safetensors header)", path)


def read_safetensors(path: str | Path) -> dict:
    """Tensors of a safetensors file (e.g. third-party weights), after the same checks as a checkpoint."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise InputError("weights file not found", path)
    sniff_weights(path)
    try:
        return load_file(str(path))
    except (SafetensorError, OSError) as e:
        raise InputError(f"not a safetensors file ({e})", path) from None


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


def read_model_json(path: str | Path) -> dict:
    """The ``model`` section of a checkpoint's JSON (without building the network); InputError when bad."""
    _, cfg_path = checkpoint_paths(path)
    if not cfg_path.is_file():
        raise InputError("model checkpoint file not found (expected NAME.safetensors with NAME.json)", cfg_path)
    try:
        meta = json.loads(cfg_path.read_text())
        if meta.get("format") != FORMAT:
            raise ValueError(f"format is {meta.get('format')!r}, not {FORMAT!r}")
        return dict(meta["model"])
    except (ValueError, KeyError, TypeError, AttributeError, UnicodeDecodeError) as e:
        raise InputError(f"bad model config ({e})".replace("\n", " "), cfg_path) from None


_INFERENCE: dict = {}  # (weights file, its mtime and size, device) -> (model, model_id)


def load_inference_model(path: str | Path, device: str = "cpu"):
    """:func:`load_model`, kept in this process for the next stage that asks for the same file (``localize`` runs
    encode-scene, match and the guided match with one model). For inference only: the model must not be trained or
    changed (training loads its own with :func:`load_model`)."""
    weights, _ = checkpoint_paths(path)
    try:
        st = weights.stat()
        key = (str(weights.resolve()), st.st_mtime_ns, st.st_size, str(device))
    except OSError:
        return load_model(path, device)  # not there: load_model says so
    if key not in _INFERENCE:
        _INFERENCE.clear()  # one model at a time
        _INFERENCE[key] = load_model(path, device)
    return _INFERENCE[key]


def load_model(path: str | Path, device: str = "cpu"):
    """(model in eval mode, model_id = sha256 of the weights file). Config and weights must agree exactly."""
    import torch

    from ..artifacts import sha256_file
    from .model import GSVisLoc

    weights, cfg_path = checkpoint_paths(path)
    if weights.is_file():
        sniff_weights(weights)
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
    state = read_safetensors(weights)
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
