#!/usr/bin/env python3
"""Write a random INRIA 3DGS PLY (statistics of a trained file) for trying the pipeline without data.

    python3 scripts/make_ply.py demo.ply --gaussians 200000 --sh-degree 3
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stages.gaussians import write_ply  # noqa: E402
from stages.gaussians.random import random_gaussians  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("output", type=Path)
    ap.add_argument("--gaussians", type=int, default=200_000)
    ap.add_argument("--sh-degree", type=int, default=3, choices=[0, 1, 2, 3])
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    write_ply(a.output, random_gaussians(a.gaussians, a.sh_degree, a.seed))
    print(f"wrote {a.output} ({a.gaussians:,} Gaussians, SH degree {a.sh_degree}, {a.output.stat().st_size:,} bytes)")


if __name__ == "__main__":
    main()
