"""Image encoder: the first two stages of a timm ConvFormer, a coarse head at H/8 and an FPN path to H/2."""
from __future__ import annotations

import warnings
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def conv_bn_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def create_backbone(name: str, weights: str | Path | None) -> nn.Module:
    """timm ConvFormer stages 0-1 (strides 4 and 8) as a features_only model.

    ``weights``: a local checkpoint file (through timm's ``pretrained_cfg_overlay=dict(file=...)``), the word
    ``"hub"`` to download from the model hub (only where one is reachable), or None for random initialisation
    (with a warning: the paper starts from ImageNet weights).
    """
    import timm

    kw = dict(features_only=True, out_indices=(0, 1))
    if weights is None:
        warnings.warn(f"{name}: no backbone weights given; random initialisation (pass --backbone-weights FILE "
                      "for ImageNet weights)", stacklevel=2)
        return timm.create_model(name, pretrained=False, **kw)
    if str(weights) == "hub":
        return timm.create_model(name, pretrained=True, **kw)
    from ..errors import InputError
    from .weights import sniff_weights

    path = Path(weights)
    if not path.is_file():
        raise InputError("backbone weights file not found", path)
    sniff_weights(path)  # timm would torch.load (unpickle) anything that is not named .safetensors
    if path.suffix != ".safetensors":
        raise InputError("backbone weights must be a .safetensors file (timm chooses its loader by the name)", path)
    return timm.create_model(name, pretrained=True, pretrained_cfg_overlay=dict(file=str(path)), **kw)


class ImageEncoder(nn.Module):
    """image (B, 3, H, W) in [0, 1] -> coarse (B, C_c, H/8, W/8), fine (B, C_f, H/2, W/2).

    Coarse: the stride-8 ConvFormer stage projected to C_c. Fine: FPN-style top-down path
    (1/8 -> 1/4, fused with the stride-4 stage, -> 1/2, fused with a stride-2 convolutional stem).
    ``fine=False`` (the coarse-only ablation) builds no fine path and returns None for the fine map.
    """

    def __init__(self, backbone: str, coarse_dim: int, fine_dim: int, weights: str | Path | None = None,
                 fine: bool = True):
        super().__init__()
        self.backbone = create_backbone(backbone, weights)
        c4, c8 = self.backbone.feature_info.channels()
        self.stem2: nn.Sequential | None = None
        if fine:  # (created first: the seeded initialisation of the full model depends on the order)
            self.stem2 = nn.Sequential(conv_bn_relu(3, fine_dim // 2, 2), conv_bn_relu(fine_dim // 2, fine_dim // 2))
        self.coarse = nn.Conv2d(c8, coarse_dim, 1)
        if fine:
            self.lat8 = nn.Conv2d(c8, fine_dim, 1)
            self.lat4 = nn.Conv2d(c4, fine_dim, 1)
            self.lat2 = nn.Conv2d(fine_dim // 2, fine_dim, 1)
            self.smooth4 = conv_bn_relu(fine_dim, fine_dim)
            self.smooth2 = nn.Sequential(conv_bn_relu(fine_dim, fine_dim), nn.Conv2d(fine_dim, fine_dim, 3, 1, 1))
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, image_B3HW: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        x = (image_B3HW - self.mean) / self.std
        f4, f8 = self.backbone(x)  # (B, c4, H/4, W/4), (B, c8, H/8, W/8)
        coarse = self.coarse(f8)  # (B, C_c, H/8, W/8)
        if self.stem2 is None:
            return coarse, None
        s2 = self.stem2(x)  # (B, C_f/2, H/2, W/2)
        y = self.lat8(f8)
        y = self.smooth4(F.interpolate(y, size=f4.shape[-2:], mode="bilinear", align_corners=False) + self.lat4(f4))
        fine = self.smooth2(F.interpolate(y, size=s2.shape[-2:], mode="bilinear", align_corners=False) + self.lat2(s2))
        return coarse, fine  # (B, C_c, H/8, W/8), (B, C_f, H/2, W/2)
