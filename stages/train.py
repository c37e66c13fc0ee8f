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

The code lives in ``stages/training/`` by role (config, data, loop, validation, checkpoint); this module is the
stage's entry point.
"""
from .training import MODES, RECIPES, TrainConfig, Trainer, dist_info, init_distributed, lr_factor, trajectory

_trajectory = trajectory  # the name the tests and older scripts use

__all__ = ["MODES", "RECIPES", "TrainConfig", "Trainer", "dist_info", "init_distributed", "lr_factor", "trajectory"]
