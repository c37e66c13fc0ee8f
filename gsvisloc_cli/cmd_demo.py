"""``gsvisloc demo``."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .app import DebugOpt, JsonOpt, QuietOpt, app, guarded
from .weights import resolve_model


@app.command("demo")
@guarded("demo")
def demo_cmd(
    work: Optional[Path] = typer.Option(None, "--work", help="Folder for the scene and outputs "
                                                             "(default: ~/.cache/gsvisloc/demo)."),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="Model checkpoint (default: the shipped one)."),
    oracle_matches: bool = typer.Option(False, "--oracle-matches", help="Matches from the ground truth instead of "
                                                                        "the network (checks pnp/refine/evaluate)."),
    refine_iterations: int = typer.Option(3, help="GS-CPR iterations."),
    json_out: bool = JsonOpt, quiet: bool = QuietOpt, debug: bool = DebugOpt,
):
    """Make (or reuse) a small synthetic room, localize its 10 test views and print the metrics."""
    from rich.table import Table

    from stages import demo

    from .console import err, print_json

    if not oracle_matches:
        model = resolve_model(model)
    res = demo.run(work, model, oracle_matches, refine_iterations, log=(lambda s: None) if quiet else
                   (lambda s: err.print(s, soft_wrap=True)))
    if not quiet:
        t = Table(title="demo room, 10 test views" + (" — ORACLE MATCHES, not the network" if oracle_matches else ""),
                  title_justify="left")
        for c in ("stage", "localized", "median", "< 1 cm, 1°", "< 5 cm, 5°", "< 10 cm, 5°"):
            t.add_column(c)
        for label, m in (("pnp", res["pnp"]), ("pnp + refine", res["final"])):
            r = m["recall"]
            t.add_row(label, f"{m['num_localized']}/{m['num_queries']}",
                      f"{m['median_t_cm']:.3g} cm / {m['median_r_deg']:.3g}°", f"{100 * r['1cm_1deg']:.0f}%",
                      f"{100 * r['5cm_5deg']:.0f}%", f"{100 * r['10cm_5deg']:.0f}%")
        err.print(t)
        err.print(f"metrics: {res['metrics']}, error CDF: {res['plot']}", soft_wrap=True)
    if json_out:
        from stages.evaluate import _json_safe

        print_json(_json_safe({k: ({kk: vv for kk, vv in v.items() if kk != "per_query"} if isinstance(v, dict)
                                   and "per_query" in v else v) for k, v in res.items()}))
