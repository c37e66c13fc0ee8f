"""Training settings: one frozen dataclass, a recipe per preset, and what decides a run's trajectory."""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

from ..errors import InputError

MODES = ("single", "multi", "cross")

# The training recipe of each preset. ``cpu``: 2 CPU cores, a run bounded by --minutes (why each value: EXPERIMENTS.md's
# summary; H-ADAM, H-SG, F1, H-FR). ``paper``: the paper's GPU setting (section 4).
RECIPES = {
    "cpu": dict(epochs=1000, lr=1e-3, batch_size=4, schedule="cosine", warmup_steps=20, augment=0.0, fine_target="ce",
                soft_sigma=2.0, fine_jitter=0.3, fine_jitter_reach=True),
    "paper": dict(epochs=100, lr=1e-4, batch_size=1, schedule="constant", warmup_steps=0, augment=0.0,
                  fine_target="l2", freeze_scene_stage0=False),
}
# The cpu recipe's training resolution by the run's point layout (the model records it, and localize queries at
# it): rooms (the grid) at 256 x 192, objects (adaptive) at 320 x 240 (EXPERIMENTS.md, H-I).
IMAGE_SIZES = {"cpu": {"grid": (256, 192), "adaptive": (320, 240)}}


def recipe_image_size(preset: str, point_layout: str, portrait: bool = False) -> tuple[int, int] | None:
    """The recipe's training (width, height) for a model of ``point_layout``, or None: the model preset's. The
    sizes above are landscape (4:3); ``portrait`` (training views taller than wide, as phones shoot) gives the
    same size transposed, e.g. 192 x 256, so that a portrait capture keeps its orientation (a 9:16 phone frame is
    squeezed 2.4x in aspect at 256 x 192, 1.3x at 192 x 256)."""
    size = IMAGE_SIZES.get(preset, {}).get(point_layout)
    return None if size is None else (min(size), max(size)) if portrait else size


def portrait_majority(portrait: int, landscape: int) -> bool:
    """Whether training views of which ``portrait`` are taller than wide and ``landscape`` wider than tall train
    portrait: when the portrait ones are more (a tie, or square views only, keeps the recipe's landscape size)."""
    return portrait > landscape


# The cpu recipe's first KPConv stage is frozen when a run fine-tunes (freeze_scene_stage0 None: auto; H-FZ), and a
# run from trained weights (--init-from) takes the recipe's rate too (H-FT).

# What a checkpoint written before a field existed was trained with (from_json fills these in, so that an old
# run's trajectory and a resumed old run stay what they were).
LEGACY = dict(schedule="constant", warmup_steps=0, final_lr=1.0, augment=0.0, coarse_target="exact",
              negatives=0.0, minutes=None, frame_aug=0.0, amp=None, fine_target="l2",
              fine_jitter=0.0, fine_jitter_reach=False, freeze_scene_stage0=False, novel_ratio=0.0)

# Recipe settings that a resumed run takes from its folder unless told (so that a run begun under an earlier recipe
# default goes on as it began, instead of being refused as a run of other settings).
RESUME_KEEPS = ("freeze_scene_stage0", "fine_jitter", "fine_jitter_reach", "novel_ratio", "novel_shift", "novel_turn",
                "novel_orbit", "novel_zoom")


@dataclass(frozen=True)
class TrainConfig:
    preset: str = "cpu"
    mode: str = "single"
    epochs: int = 1000
    lr: float = 3e-4
    batch_size: int = 4          # views per step; they share one scene encoding
    image_width: int | None = None   # network input while training (None: the preset's)
    image_height: int | None = None
    fine: bool = True            # the paper trains multi/cross without the fine level
    freeze_image_encoder: bool = False  # ablation: the ConvFormer backbone is not fine-tuned
    freeze_scene_stage0: bool | None = None  # the KPConv encoder's first stage (on every input Gaussian) is not
    #                                    trained: no backward through it, and its output is computed once per scene
    #                                    input. None (auto): frozen when the run starts from trained weights
    #                                    (init_from), trained from random ones; see stage0_frozen()
    scene_encoder: str | None = None    # ablation "linear"; None: the model config's (kpconv)
    align: bool | None = None           # ablation False; None: the model config's (True)
    fine_level: bool | None = None      # ablation False (coarse only, no fine heads); None: the model config's
    max_fine: int = 256          # ground-truth pairs given to the fine level per view
    colour_jitter: float = 0.2
    augment: float = 0.0         # probability that a view is zoomed / cropped / rotated (0: never)
    aug_zoom: float = 1.3        # largest zoom (the crop is 1/zoom of the image on each axis)
    aug_rotate: float = 10.0     # largest in-plane rotation, degrees
    novel_ratio: float = 0.0     # virtual training views rendered off the mapping path, per photo (training/novel.py)
    novel_shift: float = 0.25    # their largest displacement, as a share of the scene's median depth
    novel_turn: float = 10.0     # their largest change of yaw, pitch and roll, degrees
    novel_orbit: float = 40.0    # aimed views: the largest turn of a photo's ray about the surface point it sees
    novel_zoom: float = 1.2      # their focal length times [1 / zoom, zoom]
    frame_aug: float = 0.0       # probability, per scene and epoch, that the scene and its cameras move to a
    #                              random frame (uniform rotation, scale 2^U(-frame_scale, frame_scale)): a
    #                              scene's world frame is arbitrary, so a cross-scene model must not learn it
    frame_scale: float = 1.0
    colour_aug: float = 0.0      # probability, per scene and epoch, that the scene's Gaussians and all its
    #                              training images get one colour change together (gain, bias, saturation of
    #                              strength colour_jitter) instead of each image its own jitter: colour is
    #                              then a cue shared by both sides, not a constant of the scene to learn
    coarse_target: str = "soft"  # exact: -log S at the point's cell (the paper) | soft: cross-entropy with a
    #                              Gaussian target over the 3 x 3 cells around it (neighbours are not strangers)
    soft_sigma: float = 4.0      # its standard deviation, network pixels (half a coarse cell; the cpu recipe's: 2)
    fine_target: str = "l2"      # l2: LoFTR's ||x - x_gt|| / sigma^2 on the expected position (the paper) | ce:
    #                              cross-entropy of the heatmap with the target's bilinear split over fine pixels
    fine_jitter: float = 0.0     # probability that a fine training window is a neighbour of the point's cell
    fine_jitter_reach: bool = False  # only to a neighbour whose window contains the point (the three on the
    #                                  point's side of its cell centre for the 8-wide centred window)
    fine_weight: float = 1.0     # the fine loss's weight in the sum with the coarse one (and the dustbin terms)
    negatives: float = 1.0       # weight of the dustbin terms (points not seen, cells showing none; dustbin models)
    schedule: str = "cosine"     # constant | cosine (to final_lr x lr at the end of --minutes, or of the epochs)
    warmup_steps: int = 20       # linear warm-up from lr / warmup_steps
    final_lr: float = 0.05
    minutes: float | None = None  # the run's budget: wall minutes over every invocation, preparation and
    #                               validation included (the schedule's horizon when given)
    steps: int | None = None     # the run's budget in optimizer steps over every invocation (the schedule's
    #                              horizon when given): runs on machines of different speed take the same steps
    val_views: int = 10          # validation views per scene (evenly spaced among the test views)
    val_thresholds: tuple[float, ...] = (0.0, 0.1, 0.3)  # 0: every mutual nearest neighbour
    rel_tol: float = 0.05        # occlusion test: |z - rendered depth| <= max(rel_tol * depth, abs_tol)
    abs_tol_voxels: float = 1.0  # abs_tol in units of the encoder's last voxel size
    amp: str | None = None       # "bf16": the forward pass under bfloat16 autocast (for GPUs); None: float32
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
        if self.coarse_target not in ("exact", "soft"):
            raise InputError(f"coarse_target {self.coarse_target!r}: expected exact or soft")
        if self.fine_target not in ("l2", "ce"):
            raise InputError(f"fine_target {self.fine_target!r}: expected l2 or ce")
        if not self.fine_weight >= 0.0:
            raise InputError(f"fine_weight {self.fine_weight} must be 0 or more")
        if not 0.0 <= self.fine_jitter <= 1.0:
            raise InputError(f"fine_jitter {self.fine_jitter} must be in [0, 1]")
        if self.schedule not in ("constant", "cosine"):
            raise InputError(f"--schedule {self.schedule!r}: expected constant or cosine")
        if not 0.0 <= self.frame_aug <= 1.0 or self.frame_scale < 0:
            raise InputError("frame_aug must be in [0, 1] and frame_scale not negative")
        if not 0.0 <= self.colour_aug <= 1.0:
            raise InputError(f"colour_aug {self.colour_aug} must be in [0, 1]")
        if not 0.0 <= self.augment <= 1.0 or self.aug_zoom < 1.0:
            raise InputError("--augment must be in [0, 1] and the zoom at least 1")
        if not (0.0 <= self.novel_ratio <= 20.0 and self.novel_shift >= 0 and 0 <= self.novel_turn <= 90
                and 0 <= self.novel_orbit <= 90 and self.novel_zoom >= 1.0):
            raise InputError("novel_ratio must be in [0, 20], novel_shift >= 0, novel_turn and novel_orbit in [0, 90], "
                             "novel_zoom >= 1")
        if self.amp not in (None, "bf16"):
            raise InputError(f"amp {self.amp!r}: expected bf16 (or none)")
        if self.minutes is not None and self.minutes < 0:
            raise InputError(f"--minutes {self.minutes} must not be negative")
        if self.freeze_scene_stage0 not in (None, True, False):
            raise InputError(f"freeze_scene_stage0 {self.freeze_scene_stage0!r}: expected true, false or null (auto)")
        if self.steps is not None and self.steps < 1:
            raise InputError(f"--steps {self.steps} must be at least 1")

    @classmethod
    def for_preset(cls, preset: str = "cpu", **overrides) -> "TrainConfig":
        """The preset's recipe (RECIPES), with the given settings (None: the recipe's) on top."""
        if preset not in RECIPES:
            raise InputError(f"--preset {preset!r}: expected one of {', '.join(RECIPES)}")
        given = {k: v for k, v in overrides.items() if v is not None}
        return cls(preset=preset, **{**RECIPES[preset], **given})

    def stage0_frozen(self, model_scene_encoder: str = "kpconv") -> bool:
        """Whether the KPConv encoder's first stage is frozen: the setting, or when auto (None) whether the run
        starts from trained weights and its model (``model_scene_encoder``, the model config's, unless this
        config's ablation switch overrides it) has that encoder."""
        if self.freeze_scene_stage0 is None:
            return self.init_from is not None and (self.scene_encoder or model_scene_encoder) == "kpconv"
        return self.freeze_scene_stage0

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "TrainConfig":
        """Keys a checkpoint lacks (one written before they existed) take what such runs used (LEGACY), else
        their defaults."""
        known = {f.name for f in fields(cls)}
        d = {**LEGACY, **{k: v for k, v in d.items() if k in known}}
        d["val_thresholds"] = tuple(d.get("val_thresholds", (0.0, 0.05, 0.2)))
        return cls(**d)

    def with_(self, **changes) -> "TrainConfig":
        return replace(self, **changes)


def trajectory(cfg: TrainConfig, model_scene_encoder: str = "kpconv") -> dict:
    """The settings that decide which steps a run takes (a resumed run may extend epochs, minutes or steps, or change
    validation).

    The model-side switches (scene_encoder, align, fine_level) are left to the comparison of the model configs,
    which sees the value they resolve to: ``--scene-encoder kpconv`` given or not is the same run.
    """
    d = cfg.to_json()
    d["freeze_scene_stage0"] = cfg.stage0_frozen(model_scene_encoder)  # auto or given, the same steps
    for k in ("epochs", "minutes", "steps", "val_views", "val_thresholds", "checkpoint_every", "scene_encoder", "align",
              "fine_level"):
        d.pop(k)
    return d
