"""2D-2D matchers for refine: ``match(name)(image0_rgb, image1_rgb) -> (kp0 (M, 2), kp1 (M, 2))``.

Keypoints follow the project's convention: pixel (i, j) has its centre at (i + 0.5, j + 0.5).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from ..errors import InputError
from .sift import CONTRAST, SiftMatcher

Matcher = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
NAMES = ("sift", "loftr")


def get_matcher(name: str, weights: str | None = None, device: str = "cpu", sift_contrast: float = CONTRAST) -> Matcher:
    """``sift`` (OpenCV, no weights; ``sift_contrast`` is its contrastThreshold) or ``loftr`` (kornia, ``weights``
    = a local .safetensors file). MASt3R is not offered: its package is not on PyPI."""
    if name == "sift":
        if weights:
            raise InputError("the sift matcher takes no --matcher-weights")
        return SiftMatcher(contrast=sift_contrast)
    if name == "loftr":
        from .loftr import LoFTRMatcher

        return LoFTRMatcher(weights=weights, device=device)
    raise InputError(f"unknown matcher {name!r}; available: {', '.join(NAMES)}")
