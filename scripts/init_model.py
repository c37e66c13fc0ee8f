#!/usr/bin/env python3
"""Write a randomly initialised GSVisLoc checkpoint (safetensors + JSON) of a preset.

For plumbing checks and tests only: its matches are meaningless until it is trained (`gsvisloc train`).

    python3 scripts/init_model.py --preset cpu -o /tmp/random_cpu.safetensors [--seed 0]
"""
from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    import torch

    from stages.nets.config import preset
    from stages.nets.model import GSVisLoc
    from stages.nets.weights import save_model

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="cpu", choices=["cpu", "paper"])
    ap.add_argument("-o", "--output", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backbone-weights", default=None, help="timm ConvFormer checkpoint file (else random)")
    a = ap.parse_args()
    torch.manual_seed(a.seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore" if a.backbone_weights is None else "default")
        model = GSVisLoc(preset(a.preset), backbone_weights=a.backbone_weights)
    path = save_model(model, a.output, extra={"note": "random initialisation: not trained"})
    print(f"wrote {path} ({sum(p.numel() for p in model.parameters()) / 1e6:.1f} M parameters, preset {a.preset})")


if __name__ == "__main__":
    main()
