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
    unseen: bool = typer.Option(False, "--unseen", "--cross-scene",
                                help="Use the shipped default model instead of the room's own: it was trained on "
                                     "another room (docs/training.md, The shipped models) and never saw this one, so this "
                                     "is a zero-shot figure (scripts/eval_unseen.py measures more scenes); the "
                                     "training-free render map's figures are printed beside it."),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="Model checkpoint (default: the demo room's "
                                                                     "model; with --unseen the shipped default)."),
    oracle_matches: bool = typer.Option(False, "--oracle-matches", help="Matches from the ground truth instead of "
                                                                        "the network (checks pnp/refine/evaluate)."),
    refine_iterations: int = typer.Option(3, help="GS-CPR iterations."),
    json_out: bool = JsonOpt, quiet: bool = QuietOpt, debug: bool = DebugOpt,
):
    """Make (or reuse) the demo room and localize its 19 held-out views: by default with the model
    trained on that room's mapping views (the paper's single-scene protocol), with --unseen by the shipped
    default model (trained on another room), with --oracle-matches from ground-truth matches; prints the
    figures before (PnP) and after refinement."""
    from rich import box
    from rich.table import Table

    from stages import demo

    from .console import err, print_json

    if oracle_matches:
        title = "ORACLE MATCHES, not the network"
    elif model is not None:
        title = f"model {model}"
    elif unseen:
        title = "the shipped default model (trained on another room; never saw this one)"
    else:
        title = "the room's single-scene model, trained on its mapping views (not these)"
    if not oracle_matches:
        model = resolve_model(model, "default" if unseen else "demo_room")
    res = demo.run(work, model, oracle_matches, refine_iterations, log=(lambda s: None) if quiet else
                   (lambda s: err.print(s, soft_wrap=True)), with_render_map=unseen and not oracle_matches)
    res["what"] = title
    if not quiet:
        t = Table(box=box.SIMPLE_HEAD, title=f"demo room, {res['scene']['queries']} held-out views: {title}", title_justify="left",
                  caption="before refine: PnP on the matches; guided: PnP on the matches made again around "
                          "those poses; render map: no network, no training (SIFT on 3DGS renders "
                          "sampled in the room); after: GS-CPR, "
                          f"{refine_iterations} iterations; recall within each threshold",
                  caption_justify="left")
        for c in ("", "localized", "median", "<1cm,1°", "<5cm,5°", "<10cm,5°"):
            t.add_column(c, no_wrap=True)
        rows = (("before refine", res["pnp"]), ("guided", res["guided"]), ("after refine", res["final"]))
        if res["render_map"]:
            rm = res["render_map"]
            rows += (("render map, pnp", rm["pnp"]), ("render map, guided", rm["guided"]),
                     ("render map, refined", rm["final"]))
        for label, m in ((label, m) for label, m in rows if m is not None):
            r = m["recall"]
            t.add_row(label, f"{m['num_localized']}/{m['num_queries']}",
                      f"{_num(m['median_t_cm'])} cm, {_num(m['median_r_deg'])}°", f"{100 * r['1cm_1deg']:.0f}%",
                      f"{100 * r['5cm_5deg']:.0f}%", f"{100 * r['10cm_5deg']:.0f}%")
        err.print(t)
        err.print(f"metrics: {res['metrics']}, error CDF: {res['plot']}", soft_wrap=True)
    if json_out:
        from stages.evaluate import _json_safe

        def brief(v):  # metrics without their per-query lists, at any depth
            return {k: brief(x) for k, x in v.items() if k != "per_query"} if isinstance(v, dict) else v

        print_json(_json_safe(brief(res)))


def _num(v: float) -> str:
    """Two significant digits without an exponent (340, 27, 2.7, 0.0025)."""
    return f"{v:.0f}" if v >= 10 or v != v or v == float("inf") else f"{v:.2g}"
