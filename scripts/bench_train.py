"""``bench.py train-step``: where a training step's time goes (the cpu preset's recipe, one scene).

Times each part of ``Trainer.train_step`` by wrapping the model's stages and the backward pass, as training runs and
with each of its two exact shortcuts off: the scene encoder's reuse of the scene geometry (off: every step computes
it again, the frozen first stage's output included) and the scene stream's first self-attention layer computed once
for the step's views (off: once per view, as the aligner ran it before ``attention._self_once``); or with the given
``--variant`` settings. Every column starts where ``gsvisloc train`` would, and the columns' steps are interleaved;
every column's Trainer is held at once (memory grows with them).
"""
from __future__ import annotations

import collections
import os
import sys
import tempfile
import time
import warnings

import numpy as np

PARTS = [("encode_scene", "scene encoder forward (KPConv)"), ("image", "image encoder forward"),
         ("aligner", "alignment forward"), ("coarse", "coarse matching forward"), ("fine", "fine heatmaps forward"),
         ("backward", "backward (all of it)"), ("step", "Adam step")]


def _wrap(obj, name: str, label: str, times: dict) -> None:
    f = getattr(obj, name)

    def timed(*a, **k):
        t = time.perf_counter()
        r = f(*a, **k)
        times[label].append(time.perf_counter() - t)
        return r

    setattr(obj, name, timed)


def make_timed_trainer(scene: str, gaussians: int | None, reuse: bool, run_dir: str,
                       settings: tuple[dict, dict] = ({}, {}), self_once: bool = True) -> tuple[object, dict]:
    """A Trainer whose model stages and optimizer step record their seconds into the returned dict (the backward is
    recorded by :func:`time_interleaved`). ``run_dir`` keeps the depth maps rendered for the ground truth, so that
    a second Trainer does not redo them. ``settings``: (training, model) settings on top of the cpu preset's, as
    ``gsvisloc train --set`` takes. The run starts where ``gsvisloc train`` would (``--init-from auto``: the
    shipped model when the architecture is its, after the point layout the scene takes), so that what the recipe
    resolves from the start (the frozen first KPConv stage, the training size of the layout) is what is timed."""
    from pathlib import Path

    from gsvisloc_cli.cmd_train import _recipe_size, resolve_model
    from stages.training.config import TrainConfig
    from stages.training.loop import Trainer

    model_set = {**settings[1], **({} if gaussians is None else dict(num_gaussians=gaussians))}
    ablate = {k: settings[0][k] for k in ("scene_encoder", "align", "fine_level") if k in settings[0]}
    mcfg, init_path, digest, lines = resolve_model("cpu", model_set, ablate, "auto", [Path(scene)], None, None)
    for line in lines:
        if line and (init_path is None or line.startswith("point layout")):
            print(f"({settings}: {line})", file=sys.stderr)
    train_set = dict(settings[0])
    size = _recipe_size("cpu", mcfg, train_set, None, (None, None), [scene])  # the size train takes
    if size is not None:
        train_set.update(image_width=size[0], image_height=size[1])
    cfg = TrainConfig.for_preset("cpu", minutes=30, init_from=digest, **train_set)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = Trainer(cfg, [scene], run_dir, model_config=mcfg, init_from=init_path)
    m, times = tr.model, collections.defaultdict(list)
    if not reuse:
        m._geometry_cache = lambda scene_in, feats: {}  # a fresh cache at every call: nothing reused
    if not self_once:
        tr.train_step = _self_per_view(tr.train_step)
    for obj, name, label in ((m, "encode_scene", "encode_scene"), (m.image_encoder, "forward", "image"),
                             (m.aligner, "forward", "aligner"), (m.coarse, "log_confidence", "coarse"),
                             (m.fine, "heatmap", "fine"), (tr.opt, "step", "step")):
        _wrap(obj, name, label, times)
    return tr, times


def _self_per_view(train_step):
    """``train_step`` with the scene's first self-attention layer run once per view of the step."""
    from stages.nets import attention

    def step(*a, **k):
        once = attention._self_once
        attention._self_once = lambda layer, x: layer(x, x)
        try:
            return train_step(*a, **k)
        finally:
            attention._self_once = once

    return step


def time_interleaved(trainers: list[tuple[object, dict]], steps: int) -> list[tuple[float, dict, int]]:
    """Step the trainers in turn (step k of each before step k + 1 of any), so that the machine's drift and the
    position of a variant in the process (a first Trainer ran 0.3-0.5 s slower per step than later ones) fall on
    all alike. -> per trainer (median step seconds, {part: median seconds}, points in the scene input) over steps
    3.. of epoch 0."""
    import torch

    current: dict = {}
    backward = torch.Tensor.backward

    def timed_backward(self, *a, **k):
        t = time.perf_counter()
        backward(self, *a, **k)
        current["times"]["backward"].append(time.perf_counter() - t)

    torch.Tensor.backward = timed_backward
    totals: list[list[float]] = [[] for _ in trainers]
    try:
        for k in range(steps):
            for (tr, times), total in zip(trainers, totals):
                current["times"] = times
                t = time.perf_counter()
                tr.train_step(0, k)
                total.append(time.perf_counter() - t)
    finally:
        torch.Tensor.backward = backward
    skip = 2  # the first steps prepare the scene input and warm up
    out = []
    for (tr, times), total in zip(trainers, totals):
        n = len(tr._scene_input(tr.train_scenes[0], 0, 0).pyramid.points[0])
        out.append((float(np.median(total[skip:])), {k: float(np.median(v[skip:])) for k, v in times.items()}, n))
    return out


def bench_train_step(args) -> str:
    import torch

    if not args.scene:
        raise SystemExit("train-step needs --scene DIR (a scene folder as `gsvisloc train --scenes` takes)")
    from gsvisloc_cli.cmd_train import _parse_settings

    steps = max(args.repeat, 3) + 2
    load0 = os.getloadavg()[0]
    variants = [(v, _parse_settings(v.split(","))) for v in args.variant or []]
    # (label, geometry reused, scene self layer once, settings)
    cols = [("as training runs", True, True, ({}, {}))] + [(f"`{v}`", True, True, st) for v, st in variants]
    if not variants:
        cols += [("geometry computed at every step", False, True, ({}, {})),
                 ("scene self layer once per view", True, False, ({}, {}))]
    with tempfile.TemporaryDirectory() as run_dir:
        trainers = [make_timed_trainer(args.scene, args.train_gaussians, reuse, run_dir, st, once)
                    for _, reuse, once, st in cols]
        (w, h), batch = trainers[0][0].net_wh, trainers[0][0].cfg.batch_size
        rows = time_interleaved(trainers, steps)
    n = rows[0][2]
    out = [f"### train-step: {args.scene}, cpu preset, {n:,} Gaussians in, batch {batch} at {w}x{h} (the first "
           f"column), {torch.get_num_threads()} threads (median of steps 3-{steps}, the columns' steps interleaved, "
           "seconds)", "",
           "| part | " + " | ".join(c[0] for c in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for key, label in PARTS:
        out.append(f"| {label} | " + " | ".join(f"{r[1].get(key, 0):.3f}" for r in rows) + " |")
    out.append("| **whole step** | " + " | ".join(f"**{r[0]:.3f}**" for r in rows) + " |")
    out.append("| vs the first column | " + " | ".join(f"{r[0] / rows[0][0]:.2f}x" for r in rows) + " |")
    out += ["", f"1-minute load average before / after: {load0:.2f} / {os.getloadavg()[0]:.2f}."]
    return "\n".join(out)
