"""LoFTR (kornia) as refine's 2D-2D matcher, from a local weights file (nothing is downloaded).

kornia's pretrained LoFTR weights come as a torch checkpoint; gsvisloc loads weights only through
safetensors, so convert the file once (``weights_only=True`` refuses anything but tensors):

    python3 -c "import torch; from safetensors.torch import save_file; \\
        save_file(torch.load('loftr_outdoor.ckpt', weights_only=True)['state_dict'], 'loftr_outdoor.safetensors')"

Images are converted to grey, resized so that the longer side is at most ``max_side`` and both sides are
multiples of 8 (LoFTR's coarse stride), and keypoints are mapped back to the original pixels. LoFTR gives
pixel-index coordinates (centre of pixel i at i, as OpenCV); ours have centres at i + 0.5.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError


def load_loftr(weights: str | Path | None, device: str = "cpu"):
    try:
        from kornia.feature import LoFTR
    except ImportError:
        raise InputError("the loftr matcher needs kornia: pip install -e '.[loftr]' (or pip install kornia)") from None
    if weights is None:
        raise InputError("the loftr matcher needs --matcher-weights FILE.safetensors (kornia's LoFTR weights, "
                         "converted as stages/matchers/loftr.py says)")
    from ..nets.weights import read_safetensors

    state = read_safetensors(weights)
    net = LoFTR(pretrained=None)
    missing, unexpected = net.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise InputError(f"not LoFTR weights ({len(missing)} missing, {len(unexpected)} unexpected tensors, e.g. "
                         f"{(missing or unexpected)[0]!r})", weights)
    return net.eval().to(device)


@dataclass
class LoFTRMatcher:
    weights: str | Path | None = None
    device: str = "cpu"
    max_side: int = 640
    min_confidence: float = 0.2
    _net: object = field(default=None, init=False, repr=False)

    def __post_init__(self):
        self._net = load_loftr(self.weights, self.device)

    def _prepare(self, rgb: np.ndarray):
        import cv2
        import torch

        h, w = rgb.shape[:2]
        s = min(1.0, self.max_side / max(h, w))
        nw, nh = max(8, int(round(w * s / 8)) * 8), max(8, int(round(h * s / 8)) * 8)
        grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
        grey = cv2.resize(grey, (nw, nh), interpolation=cv2.INTER_AREA) if (nw, nh) != (w, h) else grey
        t = torch.from_numpy(grey.astype(np.float32) / 255.0)[None, None].to(self.device)
        return t, np.array([w / nw, h / nh])

    def __call__(self, rgb0: np.ndarray, rgb1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import torch

        t0, s0 = self._prepare(rgb0)
        t1, s1 = self._prepare(rgb1)
        with torch.no_grad():
            out = self._net({"image0": t0, "image1": t1})
        keep = (out["confidence"] >= self.min_confidence).cpu().numpy()
        k0 = out["keypoints0"].cpu().numpy()[keep]
        k1 = out["keypoints1"].cpu().numpy()[keep]
        # index coordinates -> continuous (+0.5), scaled back to the original size
        return ((k0 + 0.5) * s0).astype(np.float32), ((k1 + 0.5) * s1).astype(np.float32)
