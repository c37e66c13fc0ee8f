"""--device auto|cpu|cuda (auto: CUDA when available; never hard-coded)."""
from __future__ import annotations

from .errors import InputError


def resolve_device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no CUDA device is available (use --device cpu or auto)")
    if name not in ("cpu", "cuda") and not name.startswith("cuda:"):
        raise InputError(f"--device {name!r}: expected auto, cpu or cuda")
    return name
