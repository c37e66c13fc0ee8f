"""The shipped models in this folder (docs/training.md, "The shipped models"), each NAME.safetensors + NAME.json:

- ``default``: a single-scene model of the dev room (``scripts/default_model.sh``), the default ``--model`` of every
  command and the start of a ``train`` run under the grid layout (``--init-from auto``);
- ``object``: a single-scene model of the dev object (``scripts/object_model.sh``, the adaptive point layout), the
  start of a ``train`` run whose scene takes that layout (an object-centric scene, ``--init-from auto``);
- ``demo_room``: the demo room's single-scene model (trained on its mapping views by the default recipe,
  ``scripts/demo_model.sh``), used by ``gsvisloc demo``.
"""
from __future__ import annotations

from pathlib import Path

HERE = Path(__file__).resolve().parent
# the shipped models `train --init-from auto` may start from, in this order: the first whose architecture (point
# layout included) is the run's
AUTO_STARTS = ("default", "object")


def shipped_model(name: str = "default") -> Path | None:
    p = HERE / f"{name}.safetensors"
    return p if p.is_file() and p.with_suffix(".json").is_file() else None


def default_model() -> Path | None:
    return shipped_model("default")


def resolve_model(model: Path | None, name: str = "default") -> Path:
    """``--model`` as given, or the shipped model ``name`` when it is left out."""
    if model is not None:
        return model
    p = shipped_model(name)
    if p is None:
        from stages.errors import InputError

        raise InputError("no --model given and the shipped model is missing (an incomplete install?): pass --model "
                         "CKPT", HERE / f"{name}.safetensors")
    return p
