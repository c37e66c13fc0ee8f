"""2D-2D matchers for refine: ``match(name)(image0_rgb, image1_rgb) -> (kp0 (M, 2), kp1 (M, 2))``.

Keypoints follow the project's convention: pixel (i, j) has its centre at (i + 0.5, j + 0.5).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from ..errors import InputError

Matcher = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
NAMES = ("sift",)


def get_matcher(name: str, **options) -> Matcher:
    if name == "sift":
        from .sift import SiftMatcher

        return SiftMatcher(**options)
    raise InputError(f"unknown matcher {name!r}; available here: {', '.join(NAMES)}")
