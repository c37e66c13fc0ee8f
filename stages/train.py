"""Stage ``train``: learn GSVisLoc from 3DGS scenes with posed images (paper 3.3).

Modes: ``single`` (one scene; validate on its test views), ``multi`` (several scenes, validate on their test
views), ``cross`` (train scenes; validate on the test views of held-out ``test_scenes``).

Every random choice (view order, Gaussian subsample, colour jitter) is derived from (seed, epoch, step), so a
run resumed from a checkpoint takes exactly the steps an unbroken run would. Checkpoints (every
``checkpoint_every`` steps and at the end of each epoch) hold the weights (safetensors + JSON), the optimizer
state (safetensors) and the position in the run; nothing is pickled. Metrics go to ``metrics.jsonl``.

Ablations (paper Table 5): ``scene_encoder="linear"``, ``align=False`` and ``fine_level=False`` change the
model config (see stages/nets/model.py); ``freeze_image_encoder`` freezes the pretrained ConvFormer backbone (no gradient, kept in
eval mode, not in the optimizer) while the new layers on top of it (the coarse projection, the FPN path and its
stride-2 stem) still train: they start from random weights, so freezing them too would leave the matcher random
projections to work with. ``fine=False`` (``--no-fine``, as the paper trains multi/cross models) only drops the
fine loss and keeps the untrained fine heads in the model; the coarse-only ablation is ``fine_level=False``.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import InputError

MODES = ("single", "multi", "cross")


@dataclass(frozen=True)
class TrainConfig:
    preset: str = "cpu"
    mode: str = "single"
    epochs: int = 100
    lr: float = 1e-4
    batch_size: int = 1          # views per step; they share one scene encoding
    image_width: int | None = None   # network input while training (None: the preset's)
    image_height: int | None = None
    fine: bool = True            # the paper trains multi/cross without the fine level
    freeze_image_encoder: bool = False  # ablation: the ConvFormer backbone is not fine-tuned
    scene_encoder: str | None = None    # ablation "linear"; None: the model config's (kpconv)
    align: bool | None = None           # ablation False; None: the model config's (True)
    fine_level: bool | None = None      # ablation False (coarse only, no fine heads); None: the model config's
    max_fine: int = 256          # ground-truth pairs given to the fine level per view
    colour_jitter: float = 0.2
    val_views: int = 10          # validation views per scene (evenly spaced among the test views)
    val_thresholds: tuple[float, ...] = (0.0, 0.05, 0.2)  # 0: every mutual nearest neighbour
    rel_tol: float = 0.05        # occlusion test: |z - rendered depth| <= max(rel_tol * depth, abs_tol)
    abs_tol_voxels: float = 1.0  # abs_tol in units of the encoder's last voxel size
    checkpoint_every: int = 50
    seed: int = 0
    init_from: str | None = None  # sha256 of the model checkpoint the weights start from (None: random init)

    def __post_init__(self):
        if self.mode not in MODES:
            raise InputError(f"--mode {self.mode!r}: expected one of {', '.join(MODES)}")
        if self.batch_size < 1 or self.epochs < 1:
            raise InputError("--batch-size and --epochs must be at least 1")
        if self.scene_encoder not in (None, "kpconv", "linear"):
            raise InputError(f"--scene-encoder {self.scene_encoder!r}: expected kpconv or linear")

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "TrainConfig":
        """Keys a checkpoint lacks (one written before they existed) take their defaults."""
        d = dict(d)
        d["val_thresholds"] = tuple(d.get("val_thresholds", (0.0, 0.05, 0.2)))
        return cls(**d)


def _dist_info() -> tuple[int, int]:
    """(rank, world size) of a torch.distributed run (initialised by the caller, e.g. under torchrun)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed(device: str) -> tuple[int, int]:
    """Join the process group torchrun describes (WORLD_SIZE > 1): gloo on CPU, NCCL on CUDA."""
    import os

    import torch
    import torch.distributed as dist

    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or dist.is_initialized():
        return _dist_info()
    dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    if device.startswith("cuda"):
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    else:
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // dist.get_world_size()))
    return _dist_info()


def _trajectory(cfg: TrainConfig) -> dict:
    """The settings that decide which steps a run takes (a resumed run may extend epochs or change validation).

    The model-side switches (scene_encoder, align, fine_level) are left to the comparison of the model configs,
    which sees the value they resolve to: ``--scene-encoder kpconv`` given or not is the same run.
    """
    d = cfg.to_json()
    for k in ("epochs", "val_views", "val_thresholds", "checkpoint_every", "scene_encoder", "align", "fine_level"):
        d.pop(k)
    return d


def _rng(*keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(k) & 0xFFFFFFFF for k in keys]))


@dataclass
class _Scene:
    data: "SceneData"
    gaussians: "Gaussians"        # opacity-filtered: the encoder's input
    full: "Gaussians | None" = None  # all Gaussians: for rendering depth when the scene has none
    prepared: dict = field(default_factory=dict)  # epoch -> SceneInput


class Trainer:
    def __init__(self, cfg: TrainConfig, scenes: list[str | Path], run_dir: str | Path,
                 test_scenes: list[str | Path] | None = None, backbone_weights: str | None = None,
                 device: str = "cpu", log: Callable[[str], None] = lambda s: None,
                 model_config: "ModelConfig | None" = None, init_from: str | Path | None = None):
        import torch

        from .data.scenes import load_scene_data
        from .nets.config import preset
        from .nets.model import GSVisLoc

        self.cfg, self.run_dir, self.device, self.log = cfg, Path(run_dir), device, log
        if not scenes:
            raise InputError("train needs at least one --scenes folder")
        if cfg.mode == "single" and len(scenes) != 1:
            raise InputError(f"--mode single takes one scene, got {len(scenes)}")
        if cfg.mode == "cross" and not test_scenes:
            raise InputError("--mode cross needs --test-scenes (scenes left out of training)")
        self.train_scenes = [self._load(load_scene_data(s)) for s in scenes]
        val = [load_scene_data(s) for s in test_scenes] if cfg.mode == "cross" else [s.data for s in self.train_scenes]
        self.val_scenes = [self._load(v) if cfg.mode == "cross" else t for v, t in
                           zip(val, [None] * len(val) if cfg.mode == "cross" else self.train_scenes)]
        mcfg = model_config or preset(cfg.preset)
        if cfg.image_width or cfg.image_height:
            mcfg = mcfg.with_(image_width=cfg.image_width or mcfg.image_width,
                              image_height=cfg.image_height or mcfg.image_height)
        ablate = {k: getattr(cfg, k) for k in ("scene_encoder", "align", "fine_level") if getattr(cfg, k) is not None}
        if ablate:
            mcfg = mcfg.with_(**ablate)
        self.mcfg = mcfg
        self.steps = [(si, vi) for si, s in enumerate(self.train_scenes) for vi in range(len(s.data.train))]
        if not self.steps:
            raise InputError("the training scenes have no training views")
        self.rank, self.world = _dist_info()
        self._batches: tuple = (None, [])  # (key, batches) of the last epoch asked for
        self.steps_per_epoch = len(self._epoch_batches(0, this_rank=False)) if len(self.train_scenes) > 1 else \
            math.ceil(len(self.steps) / (cfg.batch_size * self.world))
        if len(self.train_scenes) > 1:
            self.steps_per_epoch = math.ceil(self.steps_per_epoch / self.world)
        torch.manual_seed(cfg.seed)
        self.model = GSVisLoc(mcfg, backbone_weights=backbone_weights).to(device)
        if init_from is not None:
            self._init_weights(Path(init_from))
        if self.world > 1:  # every rank starts from rank 0's weights
            import torch.distributed as dist

            for p in self.model.state_dict().values():
                dist.broadcast(p, 0)
        if cfg.freeze_image_encoder:
            self.model.image_encoder.backbone.requires_grad_(False)
        self.opt = torch.optim.Adam([p for p in self.model.parameters() if p.requires_grad], lr=cfg.lr)
        self.epoch, self.step_in_epoch, self.global_step = 0, 0, 0
        self.best = -1.0
        self.train_seconds = 0.0  # training wall time over every run of this folder (validation included)
        self._tb = None  # TensorBoard writer: None until the first record, False when tensorboard is absent

    def _init_weights(self, path: Path) -> None:
        """Start from a trained model's weights (fine-tuning; a fresh optimizer). Its architecture must be the
        run's: the same config apart from the input size, which no weight depends on."""
        from .artifacts import sha256_file
        from .nets.config import ModelConfig
        from .nets.weights import checkpoint_paths, load_model, read_model_json

        saved = ModelConfig.from_json(read_model_json(path))
        size = dict(image_width=self.mcfg.image_width, image_height=self.mcfg.image_height)
        if saved.with_(**size) != self.mcfg:
            diff = sorted(k for k, v in saved.with_(**size).to_json().items() if self.mcfg.to_json().get(k) != v)
            raise InputError(f"--init-from: the checkpoint's model differs from this run's ({', '.join(diff)})", path)
        digest = sha256_file(checkpoint_paths(path)[0])
        if self.cfg.init_from != digest:
            raise InputError("--init-from: the config records another checkpoint", path)
        model, _ = load_model(path, self.device)
        self.model.load_state_dict(model.state_dict())

    def _load(self, data):
        from .gaussians import load_gaussians

        g = load_gaussians(data.ply)
        keep = np.isfinite(g.means_N3).all(1) & (g.opacities_N >= 0.9)
        need_full = any(v.depth_path is None for v in data.train)
        return _Scene(data, g.subset(keep), g if need_full else None)

    # ---------------------------------------------------------------- data
    def _scene_input(self, s: _Scene, si: int, epoch: int):
        from .nets.model import prepare_scene

        if epoch not in s.prepared:
            s.prepared = {epoch: prepare_scene(s.gaussians, self.mcfg, seed=int(_rng(self.cfg.seed, epoch, si).integers(1 << 31)))}
        return s.prepared[epoch]

    def _depth(self, s: _Scene, view) -> np.ndarray:
        if view.depth_path is not None:
            return np.load(view.depth_path)
        cache = self.run_dir / "cache" / "depth" / s.data.name / (view.name.replace("/", "__") + ".npy")
        if cache.is_file():
            return np.load(cache)
        from .artifacts import atomic_path
        from .raster import render

        d = render(s.full, view.camera, view.cam_from_world).depth_HW.astype(np.float32)
        with atomic_path(cache) as tmp:
            with open(tmp, "wb") as f:
                np.save(f, d)
        return d

    def _image(self, view, rng: np.random.Generator | None):
        import cv2
        import torch

        from .images import read_rgb

        rgb = read_rgb(view.image_path)
        W, H = self.mcfg.image_width, self.mcfg.image_height
        img = cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        if rng is not None and self.cfg.colour_jitter > 0:
            j = self.cfg.colour_jitter
            img = img * rng.uniform(1 - j, 1 + j) + rng.uniform(-j / 2, j / 2)  # contrast, brightness
            grey = img.mean(2, keepdims=True)
            img = grey + (img - grey) * rng.uniform(1 - j, 1 + j)  # saturation
            img = np.clip(img, 0, 1)
        return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].to(self.device)

    def _gt(self, s, view, points_S3, voxel):
        from .data.gt import gt_matches

        K = np.asarray(view.camera.calibration_matrix(), np.float64)
        return gt_matches(points_S3, view.cam_from_world, K, (view.camera.width, view.camera.height),
                          (self.mcfg.image_width, self.mcfg.image_height), self._depth(s, view),
                          self.cfg.rel_tol, self.cfg.abs_tol_voxels * voxel)

    # ---------------------------------------------------------------- training
    def _train_mode(self) -> None:
        """Training mode, except a frozen backbone: it stays in eval mode so that nothing in it (normalisation
        statistics, dropout or drop-path) moves or changes its output."""
        self.model.train()
        if self.cfg.freeze_image_encoder:
            self.model.image_encoder.backbone.eval()

    def train_step(self, epoch: int, k: int, update: bool = True) -> dict:
        """Step k of epoch: one scene encoding, ``batch_size`` views; returns the logged numbers.
        ``update=False`` only evaluates the loss of that step (same inputs, no optimizer step)."""
        import torch

        from .nets.losses import coarse_loss, fine_loss

        self._train_mode()
        batches = self._epoch_batches(epoch)
        picks = [self.steps[i] for i in (batches[k] if k < len(batches) else [])]
        if not picks:  # the last step of an epoch may be empty on some ranks: take part in the all-reduce only
            picks = [self.steps[batches[0][0]]]
        si = picks[0][0]
        assert all(p[0] == si for p in picks)  # a step never mixes scenes (one scene encoding)
        s = self.train_scenes[si]
        rng = _rng(self.cfg.seed, epoch, k, 7)
        scene_in = self._scene_input(s, si, epoch)
        Q, F = self.model.encode_scene(scene_in)
        q_np = Q.detach().cpu().numpy()
        imgs, gb, gi, gj, fb, fi, fj, fxy = [], [], [], [], [], [], [], []
        train_fine = self.cfg.fine and self.mcfg.fine_level
        for b, (_, vi) in enumerate(picks):
            view = s.data.train[vi]
            imgs.append(self._image(view, rng))
            gt = self._gt(s, view, q_np, scene_in.pyramid.voxels[-1])
            gb.append(np.full(len(gt.i_ids), b))
            gi.append(gt.i_ids)
            gj.append(gt.j_ids)
            sel = rng.permutation(len(gt.i_ids))[: self.cfg.max_fine] if train_fine else np.zeros(0, int)
            fb.append(np.full(len(sel), b))
            fi.append(gt.i_ids[sel])
            fj.append(gt.j_ids[sel])
            fxy.append(gt.xy[sel])
        T = lambda parts: torch.as_tensor(np.concatenate(parts), device=self.device)  # noqa: E731
        gb, gi, gj, fb, fi, fj = T(gb).long(), T(gi).long(), T(gj).long(), T(fb).long(), T(fi).long(), T(fj).long()
        out = self.model.forward_train(torch.cat(imgs), Q, F, torch.as_tensor(scene_in.centre_3, device=self.device),
                                       scene_in.extent, gb, gi, gj, fb, fi, fj)
        lc = coarse_loss(out["log_conf"], gb, gi, gj)
        lf = fine_loss(out["xy"], out["var"], T(fxy).float()) if "xy" in out else lc * 0.0
        loss = lc + lf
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
        return {"loss": float(loss.detach()), "loss_c": float(lc.detach()), "loss_f": float(lf.detach()), "num_gt": int(len(gb)),
                "views": len(picks), "num_points": int(len(q_np))}

    def _epoch_batches(self, epoch: int, this_rank: bool = True) -> list[list[int]]:
        """The epoch's steps, each a list of indices into ``self.steps`` from one scene (a step shares one scene
        encoding), seeded per run and epoch.

        One scene: torch's DistributedSampler order, this rank's share cut into ``batch_size`` pieces. Several
        scenes: each scene's views shuffled and cut into ``batch_size`` pieces (so every view is used each
        epoch, in full batches but for one per scene), the pieces shuffled, rank r taking pieces r, r + N, ...
        ``this_rank=False``: every rank's pieces (to count them).
        """
        key = (epoch, this_rank, self.rank, self.world)
        if self._batches[0] != key:  # computed once per epoch, not at every step
            self._batches = (key, self._make_epoch_batches(epoch, this_rank))
        return self._batches[1]

    def _make_epoch_batches(self, epoch: int, this_rank: bool) -> list[list[int]]:
        bs = self.cfg.batch_size
        if len(self.train_scenes) == 1:
            from torch.utils.data import DistributedSampler

            sampler = DistributedSampler(range(len(self.steps)), num_replicas=self.world, rank=self.rank,
                                         shuffle=True, seed=self.cfg.seed, drop_last=False)
            sampler.set_epoch(epoch)
            order = list(sampler)
            return [order[i:i + bs] for i in range(0, len(order), bs)]
        rng = _rng(self.cfg.seed, epoch, 11)
        first = np.cumsum([0] + [len(s.data.train) for s in self.train_scenes])
        pieces = []
        for si in range(len(self.train_scenes)):
            idx = first[si] + rng.permutation(first[si + 1] - first[si])
            pieces += [[int(i) for i in idx[j:j + bs]] for j in range(0, len(idx), bs)]
        pieces = [pieces[i] for i in rng.permutation(len(pieces))]
        return pieces[self.rank::self.world] if this_rank else pieces

    # ---------------------------------------------------------------- validation
    def validate(self) -> dict:
        import torch

        from .evaluate import pose_errors
        from .nets.matching import mutual_nearest
        from .pnp import PnPConfig, solve

        self.model.eval()
        W, H = self.mcfg.image_width, self.mcfg.image_height
        errs = {th: [] for th in self.cfg.val_thresholds}
        with torch.no_grad():
            for si, s in enumerate(self.val_scenes):
                scene_in = self._scene_input(s, si, -1)  # a fixed subsample for validation
                Q, F = self.model.encode_scene(scene_in)
                idx = np.unique(np.linspace(0, len(s.data.test) - 1, min(self.cfg.val_views, len(s.data.test))).astype(int))
                for vi in idx:
                    view = s.data.test[vi]
                    img, pts, fine, wc = self.model.align(self._image(view, None), Q, F,
                                                          torch.as_tensor(scene_in.centre_3), scene_in.extent)
                    conf = self.model.coarse.confidence(img, pts)
                    for th in self.cfg.val_thresholds:
                        b, i, j = mutual_nearest(conf, th)
                        xy, _ = self.model.locate(fine, pts[b, j], b, i, wc)
                        kp = xy.cpu().numpy() * [view.camera.width / W, view.camera.height / H]
                        r = solve(kp, Q[j].cpu().numpy(), view.camera, PnPConfig())
                        errs[th].append(pose_errors(r.cam_from_world, view.cam_from_world) if r.success
                                        else (np.inf, np.inf))
        out = {}
        for th, e in errs.items():
            t = np.array([x[0] for x in e]) * 100
            r = np.array([x[1] for x in e])
            out[f"th{th}"] = {"median_t_cm": float(np.median(t)), "median_r_deg": float(np.median(r)),
                              "recall_5cm_5deg": float(np.mean((t < 5) & (r < 5))),
                              "recall_10cm_5deg": float(np.mean((t < 10) & (r < 5))),
                              "localized": float(np.mean(np.isfinite(t)))}
        out["recall_5cm_5deg"] = max(v["recall_5cm_5deg"] for v in out.values())
        return out

    # ---------------------------------------------------------------- checkpoints
    def save(self, tag: str = "last") -> Path | None:
        if self.rank != 0:
            return None
        from safetensors.torch import save_file

        from .artifacts import atomic_path
        from .nets.weights import save_model

        self.run_dir.mkdir(parents=True, exist_ok=True)
        st = self.opt.state_dict()
        tensors = {f"{i}.{k}": v.detach().cpu().contiguous() for i, d in st["state"].items() for k, v in d.items()
                   if hasattr(v, "detach")}
        with atomic_path(self.run_dir / f"{tag}_optim.safetensors") as tmp:
            save_file(tensors, str(tmp))
        groups = [{k: v for k, v in g.items() if k != "params"} | {"params": g["params"]} for g in st["param_groups"]]
        return save_model(self.model, self.run_dir / f"{tag}.safetensors", extra={
            "train": {"config": self.cfg.to_json(), "epoch": self.epoch, "step_in_epoch": self.step_in_epoch,
                      "global_step": self.global_step, "best": self.best, "train_seconds": self.train_seconds,
                      "param_groups": groups}})

    def resume(self, tag: str = "last") -> bool:
        import torch
        from safetensors.torch import load_file

        from .nets.config import ModelConfig
        from .nets.weights import load_model

        path = self.run_dir / f"{tag}.safetensors"
        if not path.is_file():
            return False
        meta = json.loads(path.with_suffix(".json").read_text())["train"]
        saved_model = json.loads(path.with_suffix(".json").read_text())["model"]
        if _trajectory(TrainConfig.from_json(meta["config"])) != _trajectory(self.cfg) or \
                ModelConfig.from_json(saved_model) != self.mcfg:
            raise InputError("the run folder was made with other training settings; use another -o or the same "
                             "flags", self.run_dir)
        model, _ = load_model(path, self.device)
        self.model.load_state_dict(model.state_dict())
        tensors = load_file(str(self.run_dir / f"{tag}_optim.safetensors"))
        state: dict = {}
        for key, v in tensors.items():
            i, k = key.split(".", 1)
            state.setdefault(int(i), {})[k] = v
        self.opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
        self.epoch, self.step_in_epoch = meta["epoch"], meta["step_in_epoch"]
        self.global_step, self.best = meta["global_step"], meta["best"]
        self.train_seconds = float(meta.get("train_seconds", 0.0))
        torch.manual_seed(self.cfg.seed + self.global_step)
        return True

    def _log_jsonl(self, record: dict) -> None:
        if self.rank != 0:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        from .evaluate import _json_safe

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
        for k in ("loss", "loss_c", "loss_f", "num_gt"):
            if k in record:
                self._tb.add_scalar(f"train/{k}", record[k], step)
        for th, v in record.get("val", {}).items():
            if isinstance(v, dict):
                for k in ("median_t_cm", "median_r_deg", "recall_5cm_5deg", "recall_10cm_5deg"):
                    if np.isfinite(v.get(k, np.nan)):
                        self._tb.add_scalar(f"val_{th}/{k}", v[k], step)
        if "val" in record:  # once per epoch; the writer flushes step records on its own schedule
            self._tb.flush()

    def snapshot(self) -> Path | None:
        """Weights only, as ``snapshots/step{N}.safetensors`` (+ JSON with the training minutes): the points of
        a learning curve (scripts/learning_curve.py)."""
        if self.rank != 0:
            return None
        from .nets.weights import save_model

        return save_model(self.model, self.run_dir / "snapshots" / f"step{self.global_step:06d}.safetensors", extra={
            "train": {"global_step": self.global_step, "epoch": self.epoch, "train_seconds": self.train_seconds}})

    def fit(self, max_minutes: float | None = None, on_step: Callable[[dict], None] | None = None,
            snapshot_minutes: float | None = None) -> dict:
        """Train until ``epochs`` are done or ``max_minutes`` pass (then checkpoint and return). SIGINT or
        SIGTERM (Ctrl-C, ``kill``, a cluster's preemption) stop after the current step with a checkpoint, so
        that ``--resume`` continues exactly; a second signal interrupts at once."""
        stop = _StopOnSignal()
        try:
            with stop:
                return self._fit(max_minutes, on_step, stop, snapshot_minutes)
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

    def _fit(self, max_minutes, on_step, stop, snapshot_minutes=None) -> dict:
        t0 = time.monotonic()
        seconds0 = self.train_seconds
        last = {}
        next_snapshot = (math.floor(seconds0 / (60 * snapshot_minutes)) + 1) * 60 * snapshot_minutes \
            if snapshot_minutes else math.inf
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
                if max_minutes is not None and time.monotonic() - t0 > 60 * max_minutes:
                    self.save()
                    return {"stopped": "time budget", **last}
                if self._stop_requested(stop):
                    self.save()
                    return {"stopped": f"signal {stop.signum}", **last}
            val = self.validate() if self.rank == 0 else {"recall_5cm_5deg": 0.0}
            if self.world > 1:
                import torch.distributed as dist

                dist.barrier()
            self.train_seconds = seconds0 + time.monotonic() - t0
            self._log_jsonl({"epoch": self.epoch, "step": self.global_step, "total_minutes": round(self.train_seconds / 60, 3),
                             "val": val})
            if self.rank == 0:
                self.log(f"epoch {self.epoch}: " + ", ".join(
                    f"θ={k[2:]}: {v['median_t_cm']:.1f} cm/{v['median_r_deg']:.1f}°, {100 * v['recall_5cm_5deg']:.0f}% "
                    "<5cm,5°" for k, v in val.items() if k.startswith("th")))
            self.epoch += 1
            self.step_in_epoch = 0
            if val["recall_5cm_5deg"] > self.best:
                self.best = val["recall_5cm_5deg"]
                self.save("best")
            self.save()
            last = {"val": val}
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
