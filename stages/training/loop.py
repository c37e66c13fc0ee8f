"""The training loop: one step per batch of views of one scene, the learning-rate schedule, the time budget,
validation each epoch, checkpoints, logging, stopping on a signal, and torch.distributed (DDP) support."""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import InputError
from . import checkpoint
from .config import TrainConfig
from .data import epoch_batches, load_train_scene, load_view, prepare_depths, rng_for, view_depth


def dist_info() -> tuple[int, int]:
    """(rank, world size) of a torch.distributed run (initialised by the caller, e.g. under torchrun)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed(device: str) -> tuple[int, int]:
    """Join the process group torchrun describes (WORLD_SIZE > 1): gloo on CPU, NCCL on CUDA."""
    import torch
    import torch.distributed as dist

    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or dist.is_initialized():
        return dist_info()
    dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    if device.startswith("cuda"):
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    else:
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // dist.get_world_size()))
    return dist_info()


def lr_factor(cfg: TrainConfig, step: int, total_steps: int, seconds: float) -> float:
    """Multiplier of cfg.lr at ``step`` (0-based): linear warm-up over ``warmup_steps``, then constant or a
    cosine from 1 to ``final_lr`` over the run: progress is the largest of the step's share of every epoch and,
    with a ``steps`` or ``minutes`` budget, the share of it spent."""
    warm = min(1.0, (step + 1) / cfg.warmup_steps) if cfg.warmup_steps > 0 else 1.0
    if cfg.schedule == "constant":
        return warm
    p = step / max(total_steps, 1)
    if cfg.steps:
        p = max(p, step / cfg.steps)
    if cfg.minutes:
        p = max(p, seconds / (60.0 * cfg.minutes))
    p = min(p, 1.0)
    return warm * (cfg.final_lr + (1.0 - cfg.final_lr) * 0.5 * (1.0 + math.cos(math.pi * p)))


class Trainer:
    def __init__(self, cfg: TrainConfig, scenes: list[str | Path], run_dir: str | Path,
                 test_scenes: list[str | Path] | None = None, backbone_weights: str | None = None,
                 device: str = "cpu", log: Callable[[str], None] = lambda s: None,
                 model_config: "ModelConfig | None" = None, init_from: str | Path | None = None):
        import torch

        from ..data.scenes import load_scene_data
        from ..nets.config import preset
        from ..nets.model import GSVisLoc

        t0 = time.monotonic()
        self.cfg, self.run_dir, self.device, self.log = cfg, Path(run_dir), device, log
        if not scenes:
            raise InputError("train needs at least one --scenes folder")
        if cfg.mode == "single" and len(scenes) != 1:
            raise InputError(f"--mode single takes one scene, got {len(scenes)}")
        if cfg.mode == "cross" and not test_scenes:
            raise InputError("--mode cross needs --test-scenes (scenes left out of training)")
        mcfg = model_config or preset(cfg.preset)
        if cfg.image_width or cfg.image_height:
            mcfg = mcfg.with_(image_width=cfg.image_width or mcfg.image_width,
                              image_height=cfg.image_height or mcfg.image_height)
        ablate = {k: getattr(cfg, k) for k in ("scene_encoder", "align", "fine_level") if getattr(cfg, k) is not None}
        if ablate:
            mcfg = mcfg.with_(**ablate)
        self.mcfg = mcfg
        self.net_wh = (mcfg.image_width, mcfg.image_height)
        self.train_scenes = [load_train_scene(load_scene_data(s), mcfg.min_opacity, cfg.novel_ratio > 0) for s in scenes]
        self.val_scenes = [load_train_scene(load_scene_data(s), mcfg.min_opacity) for s in test_scenes] \
            if cfg.mode == "cross" else self.train_scenes
        if not any(s.data.train for s in self.train_scenes):
            raise InputError("the training scenes have no training views")
        n, secs = prepare_depths(self.run_dir, self.train_scenes)
        if n:
            log(f"rendered {n} depth maps for the ground truth in {secs:.1f} s (cached in {self.run_dir / 'cache'})")
        if cfg.novel_ratio > 0:
            from .novel import novel_views

            for si, s in enumerate(self.train_scenes):
                folder = self.run_dir / "cache" / "novel" / f"{si:03d}_{s.data.name}"
                s.data.train = s.data.train + novel_views(cfg, s, si, folder, lambda v: view_depth(self.run_dir, s, v),
                                                          log)
        self.steps = [(si, vi) for si, s in enumerate(self.train_scenes) for vi in range(len(s.data.train))]
        self.rank, self.world = dist_info()
        self._batches: tuple = (None, [])  # (key, batches) of the last epoch asked for
        self.steps_per_epoch = len(self._epoch_batches(0, this_rank=False)) if len(self.train_scenes) > 1 else \
            math.ceil(len(self.steps) / (cfg.batch_size * self.world))
        if len(self.train_scenes) > 1:
            self.steps_per_epoch = math.ceil(self.steps_per_epoch / self.world)
        torch.manual_seed(cfg.seed)
        self.model = GSVisLoc(mcfg, backbone_weights=backbone_weights).to(device)
        if init_from is not None:
            checkpoint.init_weights(self, Path(init_from))
        if self.world > 1:  # every rank starts from rank 0's weights
            import torch.distributed as dist

            for p in self.model.state_dict().values():
                dist.broadcast(p, 0)
        if cfg.freeze_image_encoder:
            self.model.image_encoder.backbone.requires_grad_(False)
        if cfg.stage0_frozen(mcfg.scene_encoder):
            if mcfg.scene_encoder != "kpconv":
                raise InputError("freeze_scene_stage0 needs the KPConv scene encoder")
            self.model.scene_encoder.s1.requires_grad_(False)
            if cfg.init_from is None:  # no start recorded (a resumed fine-tuning run records one and loads its own)
                import warnings

                warnings.warn("freeze_scene_stage0 without --init-from: the first stage keeps its random weights")
        self.opt = torch.optim.Adam([p for p in self.model.parameters() if p.requires_grad], lr=cfg.lr)
        self.epoch, self.step_in_epoch, self.global_step = 0, 0, 0
        self.best = -1.0
        self.train_seconds = 0.0  # wall time over every run of this folder (preparation and validation included)
        self._tb = None  # TensorBoard writer: None until the first record, False when tensorboard is absent
        self.prep_seconds = time.monotonic() - t0  # counted into train_seconds when fit starts

    # ---------------------------------------------------------------- data
    def _frame(self, si: int, epoch: int):
        """The epoch's frame augmentation of scene si: (scale, R, t), or None (its own frame; validation, epoch
        -1, always)."""
        if epoch < 0 or self.cfg.frame_aug <= 0:
            return None
        from ..gaussians.transform import random_similarity

        rng = rng_for(self.cfg.seed, epoch, si, 13)
        return random_similarity(rng, self.cfg.frame_scale) if rng.uniform() < self.cfg.frame_aug else None

    def _colour(self, si: int, epoch: int):
        """The epoch's colour augmentation of scene si, shared by its Gaussians and its images: (gain, bias,
        saturation), or None (each image its own jitter; validation, epoch -1, none)."""
        if epoch < 0 or self.cfg.colour_aug <= 0:
            return None
        from .data import draw_colour

        rng = rng_for(self.cfg.seed, epoch, si, 17)
        return draw_colour(self.cfg.colour_jitter, rng) if rng.uniform() < self.cfg.colour_aug else None

    def _scene_input(self, s, si: int, epoch: int):
        from ..nets.model import prepare_scene

        if epoch not in s.prepared:
            seed = int(rng_for(self.cfg.seed, epoch, si).integers(1 << 31))
            frame, g = self._frame(si, epoch), s.gaussians
            if frame is not None:
                from ..gaussians.transform import transform_gaussians

                g = transform_gaussians(g, *frame)
            colour = self._colour(si, epoch)
            if colour is not None:
                from ..gaussians.transform import colour_transform

                g = colour_transform(g, *colour)
            s.prepared = {epoch: prepare_scene(g, self.mcfg, seed=seed)}
        return s.prepared[epoch]

    def _view_geometry(self, s, si: int, epoch: int, view) -> tuple[np.ndarray, np.ndarray]:
        """The view's cam_from_world and depth map in the frame of the epoch's scene input."""
        depth = view_depth(self.run_dir, s, view)
        frame = self._frame(si, epoch)
        if frame is None:
            return view.cam_from_world, depth
        from ..gaussians.transform import transform_camera_pose

        return transform_camera_pose(view.cam_from_world, *frame), depth * np.float32(frame[0])

    def _epoch_batches(self, epoch: int, this_rank: bool = True) -> list[list[int]]:
        key = (epoch, this_rank, self.rank, self.world)
        if self._batches[0] != key:  # computed once per epoch, not at every step
            sizes = [len(s.data.train) for s in self.train_scenes]
            self._batches = (key, epoch_batches(self.cfg, sizes, epoch, self.rank, self.world, this_rank))
        return self._batches[1]

    # ---------------------------------------------------------------- training
    def _train_mode(self) -> None:
        """Training mode, except a frozen backbone: it stays in eval mode so that nothing in it (normalisation
        statistics, dropout or drop-path) moves or changes its output."""
        self.model.train()
        if self.cfg.freeze_image_encoder:
            self.model.image_encoder.backbone.eval()

    def _set_lr(self) -> float:
        f = lr_factor(self.cfg, self.global_step, self.cfg.epochs * self.steps_per_epoch, self.train_seconds)
        for g in self.opt.param_groups:
            g["lr"] = self.cfg.lr * f
        return self.cfg.lr * f

    def _autocast(self):
        """bfloat16 autocast of the network's forward pass when ``amp="bf16"`` (GPU runs; optimizer state and
        losses stay float32), else nothing."""
        import contextlib

        import torch

        if self.cfg.amp is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=str(self.device).split(":")[0], dtype=torch.bfloat16)

    def _fine_cells(self, cells: np.ndarray, rng, xy: np.ndarray | None = None) -> np.ndarray:
        """The coarse cells whose fine windows train the fine level: each ground-truth cell, or with probability
        ``fine_jitter`` one of its 8 neighbours (inside the grid), as a coarse match one cell off gives it at
        test time; the target stays the point's true position ``xy`` (network px). With ``fine_jitter_reach``
        only a neighbour whose window contains the point (none: the cell stays)."""
        p = self.cfg.fine_jitter
        if p <= 0 or len(cells) == 0:
            return cells
        wc, hc = self.net_wh[0] // 8, self.net_wh[1] // 8
        offs = np.array([(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dx or dy])
        cx, cy = cells % wc, cells // wc
        nx, ny = cx[:, None] + offs[None, :, 0], cy[:, None] + offs[None, :, 1]  # (G, 8)
        ok = np.ones(nx.shape, bool)
        if self.cfg.fine_jitter_reach:
            fine = self.model.fine
            lo = -2.0 * fine._pads()[0]  # a window's first image pixel, from its cell's corner
            for n, v in ((nx, xy[:, 0]), (ny, xy[:, 1])):
                ok &= (v[:, None] >= 8 * n + lo) & (v[:, None] < 8 * n + lo + 2 * fine.window)
            ok &= (nx >= 0) & (nx < wc) & (ny >= 0) & (ny < hc)
        # one allowed neighbour per cell, uniformly: a random key for each allowed one, the largest wins
        key = np.where(ok, rng.random(ok.shape), -1.0)
        k = key.argmax(1)
        move = (rng.random(len(cells)) < p) & ok[np.arange(len(cells)), k]
        sx = np.where(move, nx[np.arange(len(cells)), k], cx)
        sy = np.where(move, ny[np.arange(len(cells)), k], cy)
        return np.clip(sy, 0, hc - 1) * wc + np.clip(sx, 0, wc - 1)

    def train_step(self, epoch: int, k: int, update: bool = True) -> dict:
        """Step k of epoch: one scene encoding, ``batch_size`` views; returns the logged numbers.
        ``update=False`` only evaluates the loss of that step (same inputs, no optimizer step)."""
        import torch

        from ..data.gt import gt_matches
        from ..nets.losses import coarse_loss, dustbin_loss, fine_heatmap_loss, fine_loss, soft_coarse_loss

        self._train_mode()
        cfg, mcfg = self.cfg, self.mcfg
        batches = self._epoch_batches(epoch)
        picks = [self.steps[i] for i in (batches[k] if k < len(batches) else [])]
        if not picks:  # the last step of an epoch may be empty on some ranks: take part in the all-reduce only
            picks = [self.steps[batches[0][0]]]
        si = picks[0][0]
        assert all(p[0] == si for p in picks)  # a step never mixes scenes (one scene encoding)
        s = self.train_scenes[si]
        rng = rng_for(cfg.seed, epoch, k, 7)
        scene_in = self._scene_input(s, si, epoch)
        with self._autocast():
            Q, F, anchor = self.model.encode_scene(scene_in)
        q_np = Q.detach().cpu().numpy()
        voxel = scene_in.pyramid.voxels[-1]
        imgs, gb, gi, gj, gxy, fsel, fcell = [], [], [], [], [], [], []
        train_fine = cfg.fine and mcfg.fine_level
        colour = self._colour(si, epoch)
        for b, (_, vi) in enumerate(picks):
            view = s.data.train[vi]
            img, A = load_view(cfg, view, self.net_wh, rng, colour)
            imgs.append(torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1))
            cam_from_world, depth = self._view_geometry(s, si, epoch, view)
            gt = gt_matches(q_np, cam_from_world, view.camera, self.net_wh, depth, cfg.rel_tol,
                            cfg.abs_tol_voxels * voxel, net_from_img=A)
            sel = rng.permutation(len(gt.i_ids))[: cfg.max_fine] if train_fine else np.zeros(0, int)
            fsel.append(sel + sum(len(x) for x in gi))
            fcell.append(self._fine_cells(gt.i_ids[sel], rng, gt.xy[sel]))
            gb.append(np.full(len(gt.i_ids), b))
            gi.append(gt.i_ids)
            gj.append(gt.j_ids)
            gxy.append(gt.xy)
        T = lambda parts: torch.as_tensor(np.concatenate(parts), device=self.device)  # noqa: E731
        gb, gi, gj, gxy, fsel = T(gb).long(), T(gi).long(), T(gj).long(), T(gxy).float(), T(fsel).long()
        fcell = T(fcell).long()
        centre = torch.as_tensor(scene_in.centre_3, device=self.device)
        with self._autocast():
            out = self.model.forward_train(torch.stack(imgs).to(self.device), Q, F, centre, scene_in.extent,
                                           gb[fsel], fcell, gj[fsel], anchor)
        out = {k: v.float() for k, v in out.items()}  # the losses in float32
        coarse_wh = (self.net_wh[0] // 8, self.net_wh[1] // 8)
        if cfg.coarse_target == "soft":
            lc = soft_coarse_loss(out["log_conf"], gb, gi, gj, gxy, coarse_wh, cfg.soft_sigma)
        else:
            lc = coarse_loss(out["log_conf"], gb, gi, gj)
        ln = lc * 0.0
        if "log_bin_pts" in out and cfg.negatives > 0:
            ln = cfg.negatives * dustbin_loss(out["log_bin_pts"], out["log_bin_cells"], gb, gi, gj)
        if "xy" not in out:
            lf = lc * 0.0
        elif cfg.fine_target == "ce":
            lf = fine_heatmap_loss(out["fine_logits"], out["fine_origin"], gxy[fsel], mcfg.window)
        else:
            lf = fine_loss(out["xy"], out["var"], gxy[fsel])
        loss = lc + ln + cfg.fine_weight * lf
        lr = self._set_lr()
        self.opt.zero_grad(set_to_none=True)
        if update and self.world > 1:
            # every rank reduces every gradient (zeros where it had no ground truth), then steps identically
            import torch.distributed as dist

            if len(gb):
                loss.backward()
            for p in self.model.parameters():
                if not p.requires_grad:
                    continue
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
                dist.all_reduce(p.grad)
                p.grad /= self.world
            self.opt.step()
            for buf in self.model.buffers():  # BatchNorm statistics follow rank 0, as DDP's broadcast_buffers
                dist.broadcast(buf, 0)
        elif len(gb) and update:
            loss.backward()
            self.opt.step()
        d = lambda x: float(x.detach())  # noqa: E731
        return {"loss": d(loss), "loss_c": d(lc), "loss_n": d(ln), "loss_f": d(lf), "num_gt": int(len(gb)),
                "views": len(picks), "num_points": int(len(q_np)), "lr": lr}

    # ---------------------------------------------------------------- validation, checkpoints
    def validate(self) -> dict:
        from .validation import validate

        return validate(self.model, self.val_scenes, lambda s, si: self._scene_input(s, si, -1), self.cfg,
                        self.net_wh)

    def save(self, tag: str = "last") -> Path | None:
        return checkpoint.save(self, tag)

    def resume(self, tag: str = "last") -> bool:
        return checkpoint.resume(self, tag)

    def snapshot(self) -> Path | None:
        return checkpoint.snapshot(self)

    # ---------------------------------------------------------------- logging
    def _log_jsonl(self, record: dict) -> None:
        if self.rank != 0:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        from ..evaluate import _json_safe

        with open(self.run_dir / "metrics.jsonl", "a") as f:
            f.write(json.dumps(_json_safe(record)) + "\n")
        self._log_tensorboard(record)

    def _log_tensorboard(self, record: dict) -> None:
        """The same numbers as TensorBoard scalars in RUN/tensorboard, when the tensorboard package is installed."""
        if self._tb is None:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                self._tb = False
                return
            self._tb = SummaryWriter(str(self.run_dir / "tensorboard"))
        if self._tb is False:
            return
        step = record.get("step", self.global_step)
        for k in ("loss", "loss_c", "loss_n", "loss_f", "num_gt", "lr"):
            if k in record:
                self._tb.add_scalar(f"train/{k}", record[k], step)
        for th, v in record.get("val", {}).items():
            if isinstance(v, dict):
                for k in ("median_t_cm", "median_r_deg", "recall_5cm_5deg", "recall_10cm_5deg"):
                    if np.isfinite(v.get(k, np.nan)):
                        self._tb.add_scalar(f"val_{th}/{k}", v[k], step)
        if "val" in record:  # once per epoch; the writer flushes step records on its own schedule
            self._tb.flush()

    # ---------------------------------------------------------------- the loop
    def fit(self, on_step: Callable[[dict], None] | None = None, snapshot_minutes: float | None = None,
            snapshot_steps: int | None = None) -> dict:
        """Train until ``epochs`` are done or the run's ``minutes`` or ``steps`` budget is spent (then checkpoint
        and return; every call takes at least one step, so ``minutes=0`` takes exactly one, unless the step budget
        is spent already; a step budget that ends an epoch still validates it). Snapshots every
        ``snapshot_minutes`` training minutes and every ``snapshot_steps`` steps. SIGINT or SIGTERM (Ctrl-C,
        ``kill``, a cluster's preemption) stop after the current step with a checkpoint, so that ``--resume``
        continues exactly; a second signal interrupts at once."""
        stop = _StopOnSignal()
        try:
            with stop:
                return self._fit(on_step, stop, snapshot_minutes, snapshot_steps)
        finally:
            if self._tb:
                self._tb.flush()

    def _stop_requested(self, stop: "_StopOnSignal") -> bool:
        if self.world == 1:
            return stop.signum is not None
        import torch
        import torch.distributed as dist

        flag = torch.tensor([0.0 if stop.signum is None else 1.0], device=self.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)  # every rank stops at the same step
        return bool(flag.item())

    def _steps_spent(self) -> bool:
        """Whether the run's step budget is spent (the step count is the same on every rank)."""
        return self.cfg.steps is not None and self.global_step >= self.cfg.steps

    def _out_of_time(self, extra_seconds: float = 0.0) -> bool:
        """Whether the run's budget is spent (or would be after ``extra_seconds`` more); the same on every rank."""
        if self.cfg.minutes is None:
            return False
        out = self.train_seconds + extra_seconds >= 60.0 * self.cfg.minutes
        if self.world > 1:
            import torch
            import torch.distributed as dist

            flag = torch.tensor([1.0 if out else 0.0], device=self.device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            out = bool(flag.item())
        return out

    def _fit(self, on_step, stop, snapshot_minutes=None, snapshot_steps=None) -> dict:
        t0 = time.monotonic()
        seconds0 = self.train_seconds + self.prep_seconds  # this invocation's preparation counts too
        self.prep_seconds = 0.0
        self.train_seconds = seconds0
        last: dict = {}
        next_snapshot = (math.floor(seconds0 / (60 * snapshot_minutes)) + 1) * 60 * snapshot_minutes \
            if snapshot_minutes else math.inf
        val_seconds = 0.0
        if self._steps_spent():
            return {"stopped": "step budget"}
        while self.epoch < self.cfg.epochs:
            while self.step_in_epoch < self.steps_per_epoch:
                ts = time.monotonic()
                rec = self.train_step(self.epoch, self.step_in_epoch)
                self.step_in_epoch += 1
                self.global_step += 1
                self.train_seconds = seconds0 + time.monotonic() - t0
                rec.update(epoch=self.epoch, step=self.global_step, seconds=round(time.monotonic() - ts, 3),
                           minutes=round((time.monotonic() - t0) / 60, 3), total_minutes=round(self.train_seconds / 60, 3))
                self._log_jsonl(rec)
                last = rec
                if on_step:
                    on_step(rec)
                if self.global_step % self.cfg.checkpoint_every == 0:
                    self.save()
                if self.train_seconds >= next_snapshot:
                    self.snapshot()
                    next_snapshot += 60 * snapshot_minutes
                elif snapshot_steps and self.global_step % snapshot_steps == 0:
                    self.snapshot()
                if self._steps_spent() and self.step_in_epoch < self.steps_per_epoch:
                    self.save()  # (at the end of an epoch, its validation first)
                    return {"stopped": "step budget", **last}
                if self._out_of_time():
                    self.save()
                    return {"stopped": "time budget", **last}
                if self._stop_requested(stop):
                    self.save()
                    return {"stopped": f"signal {stop.signum}", **last}
            # validation, unless it would overrun the budget (then the next epoch's steps use the time)
            val = None
            if not self._out_of_time(val_seconds):
                tv = time.monotonic()
                val = self.validate() if self.rank == 0 else {"recall_5cm_5deg": 0.0}
                if self.world > 1:
                    import torch.distributed as dist

                    dist.barrier()
                val_seconds = time.monotonic() - tv
            self.train_seconds = seconds0 + time.monotonic() - t0
            if val is not None:
                self._log_jsonl({"epoch": self.epoch, "step": self.global_step,
                                 "total_minutes": round(self.train_seconds / 60, 3), "val": val})
                if self.rank == 0:
                    self.log(f"epoch {self.epoch}: " + ", ".join(
                        f"θ={k[2:]}: {v['median_t_cm']:.1f} cm/{v['median_r_deg']:.1f}°, "
                        f"{100 * v['recall_5cm_5deg']:.0f}% <5cm,5°" for k, v in val.items() if k.startswith("th")))
            self.epoch += 1
            self.step_in_epoch = 0
            if val is not None and val["recall_5cm_5deg"] > self.best:
                self.best = val["recall_5cm_5deg"]
                self.save("best")
            self.save()
            last = {"val": val} if val is not None else last
            if self._steps_spent():
                return {"stopped": "step budget", **last}
        return {"stopped": "done", **last}


class _StopOnSignal:
    """While active (main thread only), SIGINT/SIGTERM set ``signum`` instead of killing; a second one raises
    KeyboardInterrupt."""

    def __init__(self):
        self.signum = None
        self._old = {}

    def _handler(self, signum, frame):
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum

    def __enter__(self):
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc):
        import signal

        for sig, h in self._old.items():
            signal.signal(sig, h)
        return False
