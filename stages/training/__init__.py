"""``gsvisloc train``, by role: config (settings, recipes), data (scenes, depth, augmented views, batches),
loop (the Trainer: steps, schedule, budget, DDP), validation, checkpoint (save, resume, snapshots, init)."""
from .config import MODES, RECIPES, TrainConfig, trajectory
from .loop import Trainer, dist_info, init_distributed, lr_factor

__all__ = ["MODES", "RECIPES", "TrainConfig", "Trainer", "dist_info", "init_distributed", "lr_factor", "trajectory"]
