"""OpenCV SIFT with Lowe's ratio test applied both ways and mutual nearest neighbours."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


# OpenCV's contrastThreshold for refine: its own 0.04 leaves plain walls under refine's gate of 12 inliers (H-CT).
CONTRAST = 0.01


class FeatureCache:
    """Query images' SIFT features by image content, up to ``max_bytes`` (then the oldest go first)."""

    def __init__(self, max_bytes: int = 256 << 20):
        self.max_bytes, self.bytes, self.items = max_bytes, 0, {}

    def get(self, key):
        return self.items.get(key)

    def clear(self) -> None:
        self.bytes, self.items = 0, {}

    def put(self, key, value: tuple[np.ndarray, np.ndarray]) -> None:
        if key in self.items:
            return
        self.items[key] = value
        self.bytes += sum(a.nbytes for a in value)
        while self.bytes > self.max_bytes:
            self.bytes -= sum(a.nbytes for a in self.items.pop(next(iter(self.items))))


QUERY_FEATURES = FeatureCache()


@dataclass
class SiftMatcher:
    max_keypoints: int = 4000
    ratio: float = 0.8
    contrast: float = CONTRAST

    def __post_init__(self):
        import cv2

        self._sift = cv2.SIFT_create(nfeatures=self.max_keypoints, contrastThreshold=self.contrast)

    def detect(self, rgb_HW3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        gray = cv2.cvtColor(np.ascontiguousarray(rgb_HW3), cv2.COLOR_RGB2GRAY)
        kps, desc = self._sift.detectAndCompute(gray, None)
        if desc is None or len(kps) == 0:
            return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32)
        # OpenCV puts pixel centres at integers; ours are at +0.5
        return np.array([k.pt for k in kps], np.float32) + 0.5, desc.astype(np.float32)

    def _detect_query(self, rgb_HW3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`detect`, remembered in this process by the image's content: refine matches one query to a render
        per iteration, and ``localize`` refines a query again from a second start and in its retry."""
        import hashlib

        a = np.ascontiguousarray(rgb_HW3)
        key = (self.max_keypoints, self.contrast, a.shape, str(a.dtype), hashlib.blake2b(a.data, digest_size=16).digest())
        found = QUERY_FEATURES.get(key)
        if found is None:
            found = self.detect(a)
            QUERY_FEATURES.put(key, found)
        return found

    def __call__(self, rgb0: np.ndarray, rgb1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k0, d0 = self._detect_query(rgb0)
        k1, d1 = self.detect(rgb1)
        if len(k0) < 2 or len(k1) < 2:
            return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
        d2 = _sq_distances(d0, d1)  # once for both directions
        i01, ok01 = _ratio_nn(d2, self.ratio)
        i10, ok10 = _ratio_nn(d2.T, self.ratio)
        idx0 = np.flatnonzero(ok01 & (i10[i01] == np.arange(len(d0))) & ok10[i01])
        return k0[idx0], k1[i01[idx0]]


def _sq_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(Na, Nb) squared distances between the rows of a and b."""
    return (a * a).sum(1)[:, None] - 2 * a @ b.T + (b * b).sum(1)[None]


def _ratio_nn(d2: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbour (a column) of each row of the squared distances ``d2``, and whether it passes the ratio
    test."""
    part = np.argpartition(d2, 1, axis=1)[:, :2]
    d_two = np.take_along_axis(d2, part, 1)
    order = np.argsort(d_two, 1)
    best = np.take_along_axis(part, order, 1)
    d_sorted = np.sqrt(np.maximum(np.take_along_axis(d_two, order, 1), 0))
    return best[:, 0], d_sorted[:, 0] < ratio * d_sorted[:, 1]
