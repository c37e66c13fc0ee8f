"""Rich output on stderr (tables, progress) so that stdout stays free for --json."""
from __future__ import annotations

import contextlib
import json
import sys
from typing import Callable, Iterator

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

err = Console(stderr=True, highlight=False)


def warn(message: str) -> None:
    """One warning line on stderr (never wrapped, so that logs can be grepped)."""
    err.print(f"[yellow]warning:[/] {message}", soft_wrap=True)


def print_json(data) -> None:
    sys.stdout.write(json.dumps(data, indent=2, default=_default) + "\n")
    sys.stdout.flush()


def _default(o):
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)


@contextlib.contextmanager
def progress_bar(description: str, enabled: bool = True) -> Iterator[Callable[[int, int], None]]:
    """A callback ``update(done, total)`` drawing a rich progress bar on stderr (no-op when disabled)."""
    if not enabled or not err.is_terminal:
        yield lambda done, total: None
        return
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=err, transient=True) as prog:
        task = prog.add_task(description, total=None)

        def update(done: int, total: int) -> None:
            prog.update(task, completed=done, total=total)

        yield update


def kv_table(title: str, rows: dict) -> Table:
    """A two-column key/value table; rows whose value is empty are left out."""
    t = Table(title=title, title_justify="left", show_header=False, box=None, pad_edge=False)
    t.add_column(style="bold")
    t.add_column()
    for k, v in rows.items():
        if v not in ("", None):
            t.add_row(k, str(v))
    return t


def scene_table(s: dict) -> Table:
    c = s["counts"]
    t = Table(title=f"scene {s['output']}", title_justify="left", show_header=False, box=None, pad_edge=False)
    t.add_column(style="bold")
    t.add_column()
    t.add_row("source", s["source"])
    t.add_row("scene_id", s["scene_id"][:16] + "…")
    t.add_row("Gaussians in file", f"{c['num_source']:,}")
    t.add_row("dropped non-finite", f"{c['num_nonfinite']:,}")
    t.add_row(f"opacity >= {s['min_opacity']}", f"{c['num_opaque']:,}")
    cap = s["max_gaussians"] or "no cap"
    t.add_row("kept", f"{c['num_kept']:,} (max {cap}, seed {s['seed']})")
    t.add_row("SH degree", str(s["sh_degree"]))
    lo, hi = s["bbox_min"], s["bbox_max"]
    t.add_row("bounding box", " ".join(f"[{a:.3g}, {b:.3g}]" for a, b in zip(lo, hi)))
    t.add_row("robust extent", f"{s['extent_robust']:.4g} (1st-99th percentile box diagonal)")
    h = s["opacity_hist"]
    peak = max(h["counts"]) or 1
    bars = "\n".join(f"{lo_:.1f}-{hi_:.1f} {'█' * round(20 * n / peak):<20} {n:,}"
                     for lo_, hi_, n in zip(h["edges"][:-1], h["edges"][1:], h["counts"]))
    t.add_row("opacity histogram", bars)
    if s.get("notes"):
        t.add_row("notes", s["notes"])
    return t
