"""The shipped model: ``default.safetensors`` + ``default.json`` in this folder, once one is trained."""
from __future__ import annotations

from pathlib import Path

HERE = Path(__file__).resolve().parent


def default_model() -> Path | None:
    p = HERE / "default.safetensors"
    return p if p.is_file() and p.with_suffix(".json").is_file() else None
