"""``gsvisloc train``."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from .app import DebugOpt, DeviceOpt, JsonOpt, QuietOpt, app, guarded, parse_image_size


@app.command("train")
@guarded("train")
def train_cmd(
    scenes: List[Path] = typer.Option(..., "--scenes", help="Scene folder (synth output, COLMAP model + images, "
                                                            "or transforms.json); repeat for several."),
    output: Path = typer.Option(..., "--output", "-o", help="Run folder: checkpoints, metrics.jsonl."),
    preset: str = typer.Option("cpu", help="Model preset and training recipe: cpu (the best recipe measured on "
                                           "2 CPU cores; bound it with --minutes) or paper (the paper's GPU "
                                           "settings: batch 1, lr 1e-4 constant, 100 epochs, 480x480, no geometric "
                                           "augmentation)."),
    mode: str = typer.Option("single", help="single | multi | cross."),
    test_scenes: Optional[List[Path]] = typer.Option(None, "--test-scenes", help="cross mode: held-out scenes."),
    epochs: Optional[int] = typer.Option(None, help="Epochs (passes over every training view; default: the "
                                                    "recipe's, cpu 1000: --minutes ends the run, paper 100)."),
    lr: Optional[float] = typer.Option(None, help="Adam learning rate (default: the recipe's, cpu 1e-3, paper "
                                                  "1e-4; the same with --init-from)."),
    batch_size: Optional[int] = typer.Option(None, help="Views per step, sharing one scene encoding (default: "
                                                        "the recipe's, cpu 4, paper 1)."),
    schedule: Optional[str] = typer.Option(None, help="Learning rate: cosine (warm-up, then decay to 5 % over "
                                                      "--minutes or the epochs; cpu) or constant (paper)."),
    augment: Optional[float] = typer.Option(None, help="Probability of a geometric augmentation per view (zoom "
                                                       "up to 1.3, in-plane rotation up to 10 deg; default "
                                                       "0: not shown to pay within 30 minutes, EXPERIMENTS.md)."),
    image_size: Optional[str] = typer.Option(None, help="Training resolution WxH; the model records it and "
                                    "localize queries at it (default: the recipe's, cpu 256x192 for a room, 320x240 "
                                    "for an object (the adaptive point layout), transposed (192x256, 240x320) when "
                                    "most training views are portrait; paper 480x480)."),
    fine: bool = typer.Option(True, "--fine/--no-fine", help="Train the fine level (the paper skips it for multi/cross; "
                                                             "the untrained fine heads stay in the model)."),
    coarse_only: bool = typer.Option(False, "--coarse-only", help="Ablation: a model without the fine level (no fine "
                                                                  "heads; matches at coarse cell centres)."),
    freeze_image_encoder: bool = typer.Option(False, "--freeze-image-encoder",
                                              help="Ablation: do not fine-tune the ConvFormer backbone (its coarse "
                                                   "projection and FPN path still train)."),
    scene_encoder: Optional[str] = typer.Option(None, "--scene-encoder", metavar="kpconv|linear",
                                                help="linear: ablation without the 3D encoder (one linear layer on "
                                                     "sampled Gaussians). Default: kpconv."),
    no_align: bool = typer.Option(False, "--no-align", help="Ablation: no 3D-2D alignment (attention) module; "
                                                            "dual-softmax straight on the encoder outputs."),
    minutes: Optional[float] = typer.Option(None, help="The run's budget in wall minutes, everything counted: "
                                            "loading, depth rendering, training steps and validation, over "
                                            "every --resume of the folder. The run checkpoints and stops when "
                                            "it is spent (resume with a larger value to go on); the cosine "
                                            "schedule decays over it."),
    steps: Optional[int] = typer.Option(None, help="The run's budget in training steps, over every --resume "
                                        "(with --minutes too, whichever is spent first; the cosine schedule "
                                        "decays over it): runs on machines of different speed take the same "
                                        "steps, for experiments."),
    snapshot_minutes: Optional[float] = typer.Option(None, help="Keep the weights every this many training "
                                                     "minutes in RUN/snapshots/ (for a learning curve)."),
    snapshot_steps: Optional[int] = typer.Option(None, min=1, help="Keep the weights every this many steps in "
                                                 "RUN/snapshots/ (a learning curve at equal steps)."),
    resume: bool = typer.Option(False, "--resume", help="Continue from the run folder's last checkpoint."),
    backbone_weights: Optional[str] = typer.Option(None, help="ConvFormer ImageNet checkpoint file (or 'hub')."),
    init_from: str = typer.Option("auto", "--init-from", metavar="auto|none|default|object|CKPT",
                                  help="The weights the run starts from, with a fresh optimizer. auto (the "
                                       "default): the first shipped model whose architecture the run's model "
                                       "has (the default room model, else the object model, which has the "
                                       "adaptive point layout; no --set or ablation switch that changes it, no "
                                       "--backbone-weights), else random weights; it says which. none: random "
                                       "weights (training from scratch). default, object or a checkpoint: that "
                                       "model, whose architecture the run takes (--set model keys on top must "
                                       "not change it; its point_layout, num_points and num_gaussians may "
                                       "differ, and --set dustbin=true or false adds or leaves out the dustbin's "
                                       "one weight). With the cpu recipe a new "
                                       "run under auto or none that is not given --set point_layout measures "
                                       "its scenes: where half the Gaussians lie in under 5 % of a uniform "
                                       "grid's cells in every scene (an object-centric scene) it takes the "
                                       "adaptive layout, else the grid; it says which. Each start was measured "
                                       "ahead of random weights on scenes of its kind (EXPERIMENTS.md, H-SS, H-OS). "
                                       "With the cpu recipe a new run from trained weights (a KPConv encoder) "
                                       "does not train the encoder's first stage (--set "
                                       "freeze_scene_stage0=false trains it)."),
    seed: int = typer.Option(0, help="Seed of every random choice (resumed runs take the same steps)."),
    settings: Optional[List[str]] = typer.Option(None, "--set", metavar="KEY=VALUE",
                                                 help="Any training or model setting, for experiments (e.g. "
                                                      "coarse_target=exact, dustbin=false, num_points=4096; "
                                                      "EXPERIMENTS.md); repeat for several. A resumed run needs "
                                                      "the same ones."),
    device: str = DeviceOpt, json_out: bool = JsonOpt, quiet: bool = QuietOpt, debug: bool = DebugOpt,
):
    """Train GSVisLoc; resumable, with validation (median error and recall at 5 cm / 5 deg) each epoch."""
    import json
    import warnings

    from stages.devices import resolve_device
    from stages.errors import InputError
    from stages.train import TrainConfig, Trainer, init_distributed
    from stages.training.config import RESUME_KEEPS

    from .console import err, print_json, warn

    w, h = parse_image_size(image_size)
    train_set, model_set = _parse_settings(settings or [])
    ablate = {k: v for k, v in (("scene_encoder", scene_encoder), ("align", False if no_align else None),
                                ("fine_level", False if coarse_only else None)) if v is not None}
    # the architecture follows the ablation switches and the same keys given as --set training settings
    arch = {**ablate, **{k: train_set[k] for k in ("scene_encoder", "align", "fine_level") if k in train_set}}
    # what a resumed folder recorded (read once: the layout, the start and the frozen stage follow it)
    saved = json.loads((output / "last.json").read_text()) if resume and (output / "last.json").is_file() else None
    recorded = saved["train"]["config"] if saved is not None else None
    if (output / "last.safetensors").exists() and not resume:
        raise InputError("holds a run already: pass --resume to continue it, or choose another -o", output)
    if recorded is not None:
        # a folder made before the recipe's value of a setting (or before the setting: from_json fills in what the
        # run then had) resumes with what it recorded, unless told otherwise
        then = TrainConfig.from_json(recorded)
        for key in RESUME_KEEPS:
            train_set.setdefault(key, getattr(then, key))

    def train_config(init_digest: str | None) -> TrainConfig:
        return TrainConfig.for_preset(preset, mode=mode, epochs=epochs, lr=lr, batch_size=batch_size, image_width=w,
                                      image_height=h, fine=fine, seed=seed, freeze_image_encoder=freeze_image_encoder,
                                      schedule=schedule, augment=augment, minutes=minutes, steps=steps, **ablate,
                                      init_from=init_digest).with_(**train_set)

    train_config(None)  # the training settings' own checks come before any scene is read
    model_config, init_path, init_digest, lines = resolve_model(preset, model_set, arch, init_from, scenes, saved,
                                                                backbone_weights)
    size_note = _recipe_size(preset, model_config, train_set, recorded, (w, h), scenes)
    if size_note is not None:
        w, h, line = size_note
        lines.append(line)
    cfg = train_config(init_digest)
    rank, world = init_distributed(resolve_device(device))
    quiet = quiet or rank != 0  # under torchrun only rank 0 talks
    for line in lines:
        if line and not quiet:
            err.print(line, soft_wrap=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tr = Trainer(cfg, scenes, output, test_scenes, backbone_weights, resolve_device(device), init_from=init_path,
                     model_config=model_config,
                     log=(lambda s: None) if quiet else (lambda s: err.print(s, soft_wrap=True)))
    for c in caught:
        if not quiet and init_path is None and ("random initialisation" in str(c.message)
                                                 or "keeps its random weights" in str(c.message)):
            warn(str(c.message))
    if resume and tr.resume():
        err.print(f"resumed at epoch {tr.epoch}, step {tr.global_step} ({tr.train_seconds / 60:.1f} minutes "
                  "spent)") if not quiet else None
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    total = cfg.epochs * tr.steps_per_epoch if cfg.steps is None else min(cfg.epochs * tr.steps_per_epoch, cfg.steps)
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeRemainingColumn(), console=err, disable=quiet or not err.is_terminal) as prog:
        task = prog.add_task("training", total=total, completed=tr.global_step)

        def on_step(rec):
            prog.update(task, completed=rec["step"],
                        description=f"epoch {rec['epoch']} loss {rec['loss']:.3f} (c {rec['loss_c']:.3f} f {rec['loss_f']:.3f})")

        result = tr.fit(on_step=on_step, snapshot_minutes=snapshot_minutes, snapshot_steps=snapshot_steps)
    result.update(run_dir=str(output), epoch=tr.epoch, global_step=tr.global_step, best_recall_5cm_5deg=tr.best,
                  world_size=world)
    import os

    if world > 1 and os.environ.get("GSVISLOC_DDP_CHECK"):  # each rank leaves its final weights, for tests
        from safetensors.torch import save_file

        save_file({k: v.contiguous() for k, v in tr.model.state_dict().items()}, str(output / f"ddp_rank{rank}.safetensors"))
    if not quiet:
        err.print(f"{result['stopped']}: epoch {tr.epoch}, step {tr.global_step}; checkpoints in {output}")
    if json_out and rank == 0:
        print_json(result)
    if result["stopped"].startswith("signal"):  # stopped by SIGINT/SIGTERM with a checkpoint: 128 + signal
        raise typer.Exit(128 + int(result["stopped"].split()[1]))


def _recipe_size(preset: str, model_config, train_set: dict, recorded: dict | None,
                 given: tuple, scenes=()) -> tuple | None:
    """The training size of a run not told one (--image-size, --set image_width/image_height): a resumed run keeps
    the one its folder recorded (None in a folder made before the recipe had one: the preset model's, as it then
    trained); a new one takes the recipe's for its model's point layout (stages/training/config.py: IMAGE_SIZES),
    transposed (e.g. 192x256) when most training views of ``scenes`` are portrait (taller than wide; a tie keeps
    the landscape size). -> (width, height, the line to print), or None when the run was told one or the recipe
    has none."""
    if given != (None, None) or {"image_width", "image_height"} & set(train_set):
        return None
    if recorded is not None:
        return recorded.get("image_width"), recorded.get("image_height"), None
    from stages.data.scenes import view_orientations
    from stages.nets.config import preset as model_preset
    from stages.training.config import portrait_majority, recipe_image_size

    layout = (model_config or model_preset(preset)).point_layout
    if recipe_image_size(preset, layout) is None:
        return None
    portrait, landscape = view_orientations(scenes)
    tall = portrait_majority(portrait, landscape)
    size = recipe_image_size(preset, layout, portrait=tall)
    why = ""
    if portrait:
        why = (f", {'turned portrait' if tall else 'landscape'}: {portrait} of {portrait + landscape} training views "
               "are portrait (the majority's orientation decides, a tie landscape)")
    return (*size, f"training at {size[0]}x{size[1]}, the {preset} recipe's size for the {layout} layout{why} "
                   "(--image-size overrides; localize queries the model at it)")


def setting_value(text: str):
    """A ``KEY=VALUE`` item's value: JSON (numbers, true/false, null, lists as tuples) or the plain string."""
    import json

    try:
        value = json.loads(text)
    except ValueError:
        return text
    return tuple(value) if isinstance(value, list) else value


def _parse_settings(items: list[str]) -> tuple[dict, dict]:
    """``KEY=VALUE`` items -> (training settings, model settings); values are JSON (numbers, true/false, lists)
    or plain strings."""
    from dataclasses import fields

    from stages.errors import InputError
    from stages.nets.config import ModelConfig
    from stages.train import TrainConfig

    train_keys = {f.name for f in fields(TrainConfig)}
    model_keys = {f.name for f in fields(ModelConfig)} - {"name"}
    out: tuple[dict, dict] = ({}, {})
    for item in items:
        key, sep, text = item.partition("=")
        if not sep:
            raise InputError(f"--set {item!r}: expected KEY=VALUE")
        value = setting_value(text)
        if key in train_keys:
            out[0][key] = value
        elif key in model_keys:
            out[1][key] = value
        else:
            raise InputError(f"--set {key!r}: not a training or model setting")
    return out


def _model_config(preset: str, model_set: dict, init_path: Path | None):
    """The run's ModelConfig, or None for the preset's own. Fine-tuning keeps the architecture of the model it
    starts from (the preset's may have changed since), with the preset's theta_c (a fine-tuned model's confidences
    are those of a short run), fine read-out and score temperature; the --set model keys go on top."""
    if not model_set and init_path is None:
        return None
    from stages.errors import InputError
    from stages.nets.config import ModelConfig
    from stages.nets.config import preset as model_preset
    from stages.nets.weights import read_model_json

    base = model_preset(preset)
    if init_path is not None:
        base = ModelConfig.from_json(read_model_json(init_path)).with_(
            threshold=base.threshold, fine_readout=base.fine_readout, temperature=base.temperature)
    try:
        return base.with_(**model_set)
    except (TypeError, ValueError) as e:
        raise InputError(f"--set: {e}") from None


def resolve_model(preset: str, model_set: dict, arch: dict, init_from: str, scenes: list[Path], saved: dict | None,
                  backbone_weights: str | None) -> tuple:
    """What a run trains: -> (its ModelConfig or None for the preset's, the checkpoint it starts from or None, the
    sha256 it records, the lines to print). The point layout first (it may set ``model_set["point_layout"]``), then
    the start of that architecture. ``arch``: the ablation switches; ``saved``: a resumed folder's last.json."""
    from stages.nets.config import preset as model_preset

    try:
        run_model = model_preset(preset).with_(**model_set, **arch)
    except (TypeError, ValueError):
        run_model = None  # a bad --set: _model_config says what is wrong
    layout_note = _auto_layout(preset, model_set, run_model, init_from, scenes, saved)
    if run_model is not None:
        run_model = run_model.with_(**{k: model_set[k] for k in ("point_layout", "num_points") if k in model_set})
    recorded = saved["train"]["config"] if saved is not None else None
    init_path, digest, note = _resolve_init(init_from, run_model, backbone_weights, recorded)
    return _model_config(preset, model_set, init_path), init_path, digest, [layout_note, note]


def _auto_layout(preset: str, model_set: dict, run_model, init_from: str, scenes: list[Path],
                 saved: dict | None) -> str | None:
    """The cpu recipe's point layout when the run is not told one (``--set point_layout``) and does not start
    from a named model (whose layout it takes): a new run measures its training scenes (stages/training/layout.py:
    an object-centric scene gets the adaptive layout, a room the grid; ~0.5-1 s a scene, before the run's clock
    starts), a resumed one keeps its folder's. The adaptive layout so chosen comes with its own number of scene
    points (``ADAPTIVE_POINTS``) unless ``--set num_points`` gives one. Sets ``model_set["point_layout"]`` (and
    ``"num_points"``); -> the line to print, or None."""
    if preset != "cpu" or "point_layout" in model_set or init_from not in ("auto", "none"):
        return None
    if saved is not None:
        model_set["point_layout"] = saved["model"].get("point_layout", "grid")
        model_set.setdefault("num_points", saved["model"]["num_points"])
        return None
    if run_model is None:
        return None  # a bad --set: the run's own check says what is wrong
    from stages.training.layout import ADAPTIVE_POINTS, CONCENTRATED, scene_layout

    layout, shares = scene_layout(scenes, run_model)
    model_set["point_layout"] = layout
    points = ""
    if layout == "adaptive" and "num_points" not in model_set:
        model_set["num_points"] = ADAPTIVE_POINTS
        points = f", {ADAPTIVE_POINTS:,} scene points"
    share = " / ".join(f"{100 * s:.1f}" for s in shares) if len(shares) <= 4 else \
        f"{100 * min(shares):.1f}-{100 * max(shares):.1f}"
    return (f"point layout: {layout}{points} (half the Gaussians lie in {share} % of a uniform grid's cells; under "
            f"{100 * CONCENTRATED:.0f} % in every training scene, an object-centric scene, takes the adaptive layout; "
            f"--set point_layout={'grid' if layout == 'adaptive' else 'adaptive'} overrides)")


def _resolve_init(value: str, run_model, backbone_weights: str | None,
                  recorded: dict | None) -> tuple[Path | None, str | None, str | None]:
    """``--init-from`` -> (checkpoint to start from or None, the sha256 the run records, a line to print).

    ``auto`` starts from the first shipped start (``AUTO_STARTS``: the default room model, then the object
    model where it is shipped) whose architecture the run's model (``run_model``: the preset with the --set model
    keys, the point layout included, and the ablation switches; None for a bad --set) has: the default model was measured ahead of random
    weights at equal steps on every new room tried, the object model on a new object (EXPERIMENTS.md). A
    resumed run keeps what its folder recorded (``recorded``: the training config in its last.json; its
    checkpoint replaces the weights anyway), so that folders made before auto existed, or with --init-from none,
    resume unchanged. Each checkpoint file is hashed once here."""
    if value == "none":
        return None, None, None
    if value != "auto":
        path = _init_path(value)
        return path, _sha256(path), None
    from stages.nets.config import ModelConfig
    from stages.nets.weights import read_model_json
    from stages.training.checkpoint import architecture_diff

    from .weights import AUTO_STARTS, shipped_model

    starts = [(name, path) for name in AUTO_STARTS if (path := shipped_model(name)) is not None]
    if recorded is not None:
        digest = recorded.get("init_from")
        for name, path in starts:
            if digest is not None and digest == _sha256(path):
                return path, digest, None  # as --init-from NAME: the run keeps that model's architecture
        return None, digest, None
    scratch = "random initialisation (--init-from auto): "
    if not starts:
        return None, None, scratch + "no shipped start model is installed"
    if backbone_weights:
        return None, None, scratch + "--backbone-weights given"
    if run_model is None:
        return None, None, None  # a bad --set: the run's own check below says what is wrong
    nearest = None
    for name, path in starts:
        saved = ModelConfig.from_json(read_model_json(path))
        diff = architecture_diff(saved, run_model, same_layout=True)
        if not diff:
            return path, _sha256(path), (f"starting from the shipped {name} model (fine-tuning; --init-from none "
                                         "trains from random weights)")
        if nearest is None or len(diff) < len(nearest[2]):
            nearest = (name, saved, diff)
    name, saved, diff = nearest
    if "name" in diff:
        return None, None, scratch + f"the shipped {name} model is of the {saved.name} preset"
    return None, None, scratch + f"this run's model differs from the shipped {name}'s ({', '.join(diff)})"


def _init_path(value: str) -> Path:
    """``--init-from``: a checkpoint path, or the name of a model in the shipped weights folder (``default``,
    ``object``, ``demo_room``) when it names no checkpoint (a folder called ``object`` without a model in it does
    not hide the shipped model)."""
    from stages.nets.weights import checkpoint_paths

    from .weights import shipped_model

    p = Path(value)
    shipped = None if checkpoint_paths(p)[0].is_file() or p.name != value else shipped_model(value)
    return shipped or p


def _sha256(path: Path) -> str:
    from stages.artifacts import sha256_file
    from stages.errors import InputError
    from stages.nets.weights import checkpoint_paths

    weights, _ = checkpoint_paths(path)
    if not weights.is_file():
        raise InputError("--init-from: model checkpoint not found", weights)
    return sha256_file(weights)
