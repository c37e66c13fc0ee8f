#!/usr/bin/env python3
"""Package a training checkpoint as the shipped model (gsvisloc_cli/weights/default.{safetensors,json}).

    python3 scripts/package_model.py runs/cross/run/last.safetensors --threshold 0 \
        --note "cross-scene, 26 synth scenes (scripts/cross_scenes.sh), see docs/training.md"

Copies the weights unchanged (so the model_id, the sha256 of the weights file, is the checkpoint's) and writes
the JSON with the model config, the coarse threshold θc to ship (chosen on validation scenes, never on the
scenes the published figures come from), the training record (config, steps, minutes) and --note (what it
was trained on). Without --out it writes into the package's weights folder.
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--threshold", type=float, default=None, help="θc to ship (default: the checkpoint's).")
    p.add_argument("--fine-readout", choices=("mean", "peak"), default=None,
                   help="Fine read-out to ship (default: the checkpoint's); like θc, an inference setting.")
    p.add_argument("--note", default="")
    p.add_argument("--out", type=Path, default=None, help="Output NAME.safetensors (default: the shipped model).")
    a = p.parse_args()
    from gsvisloc_cli.weights import HERE
    from stages.artifacts import sha256_file
    from stages.nets.weights import checkpoint_paths, load_model

    weights, cfg_path = checkpoint_paths(a.checkpoint)
    load_model(weights)  # refuses a checkpoint whose config and weights disagree
    meta = json.loads(cfg_path.read_text())
    if a.threshold is not None:
        meta["model"]["threshold"] = a.threshold
    if a.fine_readout is not None:
        meta["model"]["fine_readout"] = a.fine_readout
    train = meta.pop("train", {})
    train.pop("param_groups", None)  # optimizer bookkeeping, not needed to use the model
    meta["provenance"] = {"note": a.note, "source_checkpoint_sha256": sha256_file(weights), "train": train}
    out = a.out or HERE / "default.safetensors"
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(weights, out)
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    load_model(out)
    print(f"{out} ({out.stat().st_size / 2 ** 20:.1f} MiB), threshold {meta['model']['threshold']}, "
          f"step {train.get('global_step')}, {train.get('train_seconds', 0) / 60:.1f} training minutes")


if __name__ == "__main__":
    main()
