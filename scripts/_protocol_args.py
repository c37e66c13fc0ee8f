"""Shared argument handling of the protocol scripts (see stages/protocols.py)."""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path


def parser(doc: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="Output folder (runs, localize outputs, tables).")
    p.add_argument("--train-args", default="", help="Extra 'gsvisloc train' flags, quoted, e.g. "
                                                    "\"--preset paper --epochs 30 --device cuda\".")
    p.add_argument("--localize-args", default="", help="Extra 'gsvisloc localize' flags, e.g. \"--threshold 0.2\".")
    return p


def add_scene_args(p: argparse.ArgumentParser, split: str = "") -> None:
    """--scenes/--scene-list (or --{split}/--{split}-list)."""
    name = split or "scenes"
    p.add_argument(f"--{name}", type=Path, nargs="*", help=f"{split or 'Scene'} folders (gsvisloc dataset output "
                                                          "+ scene.ply).")
    p.add_argument(f"--{split or 'scene'}-list", type=Path, help="A file listing such folders, one per line.")


def scenes_of(a: argparse.Namespace, split: str = "") -> list[Path]:
    return scenes(getattr(a, split or "scenes"), getattr(a, f"{split or 'scene'}_list"))


def scenes(values: list[Path] | None, list_file: Path | None) -> list[Path]:
    from stages.protocols import read_scene_list

    out = list(values or [])
    if list_file:
        out += read_scene_list(list_file)
    return out


def main(fn) -> None:
    """Run ``fn()``; a bad input ends with one line and exit code 2, as the CLI does."""
    from stages.errors import InputError

    try:
        fn()
    except InputError as e:
        sys.stderr.write(f"{Path(sys.argv[0]).name}: error: {e}\n")
        raise SystemExit(2) from None


split = shlex.split
