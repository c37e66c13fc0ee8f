"""Checkpoints of a training run: weights (safetensors + JSON), optimizer state (safetensors), the position in
the run; snapshots for learning curves; starting from another model's weights. Nothing is pickled."""
from __future__ import annotations

import json
from pathlib import Path

from ..errors import InputError
from .config import TrainConfig, trajectory

# settings of the model config that change inference only, never a weight: a checkpoint that differs in them
# still fine-tunes or resumes (its value is replaced by the run's)
INFERENCE_ONLY = ("threshold", "image_width", "image_height", "fine_readout")
# settings of what the scene encoder is given, not of any weight (each KPConv point has its own radius, so the
# kernels mean the same under either layout, and the voxel sizes follow the point count): ``--init-from CKPT``
# fine-tunes a model trained with one under another; ``--init-from auto`` takes the shipped start of the run's own
# layout (the shipped grid model fine-tuned under the adaptive layout was behind the grid on a room), whatever its
# point count (the object start, trained at 2,048 points, was a good start of 1,024-point runs; EXPERIMENTS.md, H-N)
LAYOUT = ("point_layout",)
SAMPLING = ("num_points", "num_gaussians")  # how many scene points and Gaussians
# settings of how the coarse scores are scaled, not of any weight: a run fine-tunes from a model trained under
# another value (``--init-from auto`` included) and takes its own
SCORE_ONLY = ("temperature",)
# settings that add parameters of their own to the model and change no other: a start made without one fine-tunes
# with it (the new parameters at their initial values) and a start made with one fine-tunes without it (its own are
# left out)
ADDED_HEADS = ("dustbin",)


def save(tr, tag: str = "last") -> Path | None:
    if tr.rank != 0:
        return None
    from safetensors.torch import save_file

    from ..artifacts import atomic_path
    from ..nets.weights import save_model

    tr.run_dir.mkdir(parents=True, exist_ok=True)
    st = tr.opt.state_dict()
    tensors = {f"{i}.{k}": v.detach().cpu().contiguous() for i, d in st["state"].items() for k, v in d.items()
               if hasattr(v, "detach")}
    with atomic_path(tr.run_dir / f"{tag}_optim.safetensors") as tmp:
        save_file(tensors, str(tmp))
    groups = [{k: v for k, v in g.items() if k != "params"} | {"params": g["params"]} for g in st["param_groups"]]
    return save_model(tr.model, tr.run_dir / f"{tag}.safetensors", extra={
        "train": {"config": tr.cfg.to_json(), "epoch": tr.epoch, "step_in_epoch": tr.step_in_epoch,
                  "global_step": tr.global_step, "best": tr.best, "train_seconds": tr.train_seconds,
                  "param_groups": groups}})


def architecture_diff(saved, mcfg, same_layout: bool = False) -> list[str]:
    """The model settings in which a saved model's config and a run's differ, the inference-only, score-only,
    sampling and added-head ones aside and, unless ``same_layout``, the layout (empty: the saved weights fit the
    run's model, ``init_weights`` adding or leaving out the heads)."""
    keep = {k: getattr(mcfg, k) for k in INFERENCE_ONLY + SCORE_ONLY + SAMPLING + ADDED_HEADS +
            (() if same_layout else LAYOUT)}
    return _differing(saved.with_(**keep).to_json(), mcfg.to_json())


def _differing(then: dict, now: dict) -> list[str]:
    """Keys whose values differ between two settings dicts (either may lack a key), sorted."""
    return [k for k in sorted(set(then) | set(now)) if then.get(k) != now.get(k)]


def resume(tr, tag: str = "last") -> bool:
    import torch
    from safetensors.torch import load_file

    from ..nets.config import ModelConfig
    from ..nets.weights import load_model

    path = tr.run_dir / f"{tag}.safetensors"
    if not path.is_file():
        return False
    saved = json.loads(path.with_suffix(".json").read_text())
    meta = saved["train"]
    saved_model = ModelConfig.from_json(saved["model"])
    then = trajectory(TrainConfig.from_json(meta["config"]), saved_model.scene_encoder)
    now = trajectory(tr.cfg, tr.mcfg.scene_encoder)
    then.update({f"model.{k}": v for k, v in saved_model.to_json().items()})
    now.update({f"model.{k}": v for k, v in tr.mcfg.to_json().items()})
    diff = [f"{k} {then.get(k)} (now {now.get(k)})" for k in _differing(then, now)]
    if diff:  # e.g. a run of an older default recipe: give its settings back (--lr, --set KEY=VALUE)
        raise InputError("the run folder was made with other training settings: " + ", ".join(diff) +
                         "; use another -o or the run's settings", tr.run_dir)
    model, _ = load_model(path, tr.device)
    tr.model.load_state_dict(model.state_dict())
    tensors = load_file(str(tr.run_dir / f"{tag}_optim.safetensors"))
    state: dict = {}
    for key, v in tensors.items():
        i, k = key.split(".", 1)
        state.setdefault(int(i), {})[k] = v
    tr.opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    tr.epoch, tr.step_in_epoch = meta["epoch"], meta["step_in_epoch"]
    tr.global_step, tr.best = meta["global_step"], meta["best"]
    tr.train_seconds = float(meta.get("train_seconds", 0.0))
    torch.manual_seed(tr.cfg.seed + tr.global_step)
    return True


def init_weights(tr, path: Path) -> None:
    """Start from a trained model's weights (fine-tuning; a fresh optimizer). Its architecture must be the
    run's: the same config apart from inference, score and input settings (INFERENCE_ONLY, SCORE_ONLY,
    LAYOUT, SAMPLING), which no weight depends on, and heads that only add weights (ADDED_HEADS: a head the
    checkpoint lacks keeps the run's initial values, one the run lacks is left out)."""
    from ..artifacts import sha256_file
    from ..nets.config import ModelConfig
    from ..nets.weights import checkpoint_paths, load_model, read_model_json

    saved = ModelConfig.from_json(read_model_json(path))
    diff = architecture_diff(saved, tr.mcfg)
    if diff:
        raise InputError(f"--init-from: the checkpoint's model differs from this run's ({', '.join(diff)})", path)
    digest = sha256_file(checkpoint_paths(path)[0])
    if tr.cfg.init_from != digest:
        raise InputError("--init-from: the config records another checkpoint", path)
    model, _ = load_model(path, tr.device)
    own, state = tr.model.state_dict(), model.state_dict()
    heads = set(own) ^ set(state)  # the weights of the heads only one of the two has (the rest is alike, above)
    if heads and all(getattr(saved, h) == getattr(tr.mcfg, h) for h in ADDED_HEADS):  # a bug, not the user's
        raise RuntimeError(f"--init-from: the checkpoint's weights and the run's differ in {sorted(heads)}")
    tr.model.load_state_dict({k: v for k, v in state.items() if k in own}, strict=not heads)


def snapshot(tr) -> Path | None:
    """Weights only, as ``snapshots/step{N}.safetensors`` (+ JSON with the training minutes): the points of a
    learning curve (scripts/learning_curve.py)."""
    if tr.rank != 0:
        return None
    from ..nets.weights import save_model

    return save_model(tr.model, tr.run_dir / "snapshots" / f"step{tr.global_step:06d}.safetensors", extra={
        "train": {"global_step": tr.global_step, "epoch": tr.epoch, "train_seconds": tr.train_seconds}})
