"""A posed image, the record every reader returns (the dataset adapters here, and scene assembly in
:mod:`stages.data.scenes` above them)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class View:
    name: str                  # relative to the scene's image folder
    image_path: Path
    camera: "pycolmap.Camera"
    cam_from_world: np.ndarray  # (3, 4) float64
    depth_path: Path | None = None  # expected z-depth at the original resolution (float32 .npy)
