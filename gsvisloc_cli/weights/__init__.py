"""The shipped model: ``default.safetensors`` + ``default.json`` in this folder (README "The shipped model")."""
from __future__ import annotations

from pathlib import Path

HERE = Path(__file__).resolve().parent


def default_model() -> Path | None:
    p = HERE / "default.safetensors"
    return p if p.is_file() and p.with_suffix(".json").is_file() else None


def resolve_model(model: Path | None) -> Path:
    """``--model`` as given, or the shipped model when it is left out."""
    if model is not None:
        return model
    p = default_model()
    if p is None:
        from stages.errors import InputError

        raise InputError("no --model given and the shipped model is missing (an incomplete install?): pass --model "
                         "CKPT", HERE / "default.safetensors")
    return p
