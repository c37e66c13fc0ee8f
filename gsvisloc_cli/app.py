"""The ``gsvisloc`` command line: thin Typer wrappers around ``stages.<stage>.run``.

Exit codes: 0 success, 2 bad input or usage (one line naming the file and the fault), 1 internal error
(traceback only with --debug), 130 after Ctrl-C and 143 after SIGTERM (both stop cleanly: batch stages write
the queries they finished, so that a rerun continues). Tables and progress go to stderr; ``--json`` writes a
summary to stdout; Python warnings become single ``warning:`` lines.
"""
from __future__ import annotations

import functools
import signal
import sys
import warnings

import typer

from stages import __version__

PIPELINE = """\
Locate a photo's camera (position and orientation) in a 3D Gaussian Splatting scene (GSVisLoc).

The pipeline, one stage per subcommand, each reading and writing an HDF5/JSON artifact:

\b
  scene.ply --prep-gs--> scene.h5 --encode-scene--> scene_feats.h5 --+
  query images + queries_with_intrinsics.txt ------------------------+--match--> matches.h5
  matches.h5 --pnp--> poses.h5 --refine--> refined.h5 --evaluate--> metrics.json

`localize` runs the whole chain with caching; `demo` shows it on a synthetic room; `train` learns the
network; `synth` makes posed synthetic scenes and `render` renders a 3DGS at given poses.
"""

app = typer.Typer(help=PIPELINE, no_args_is_help=True, add_completion=False, rich_markup_mode=None,
                  context_settings={"help_option_names": ["-h", "--help"]})

QuietOpt = typer.Option(False, "--quiet", "-q", help="No tables or progress on stderr.")
JsonOpt = typer.Option(False, "--json", help="Print a machine-readable summary on stdout.")
DebugOpt = typer.Option(False, "--debug", help="Show the traceback of an internal error.")
OverwriteOpt = typer.Option(False, "--overwrite", help="Replace an existing output instead of skipping it.")
DeviceOpt = typer.Option("auto", "--device", help="auto (CUDA when available), cpu or cuda.")


def parse_image_size(text: str | None) -> tuple[int | None, int | None]:
    """``--image-size WxH`` -> (W, H); None -> (None, None): the model's."""
    if not text:
        return None, None
    from stages.errors import InputError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--image-size {text!r}: expected WxH, e.g. 480x480") from None
    return w, h


def query_set(query, queries, images, camera, max_image_pixels: int, quiet: bool):
    """The queries of ``--query IMG [--camera ...]`` or ``--queries LIST --images DIR`` -> ({name: camera},
    folder the names are relative to); warns (unless quiet) when a lone query's camera is a guess."""
    from stages.errors import InputError
    from stages.geometry import read_queries
    from stages.images import single_query_camera

    from .console import warn

    if (query is None) == (queries is None):
        raise InputError("give exactly one of --query IMG or --queries LIST --images DIR")
    if query is not None:
        cam, warning = single_query_camera(query, camera, max_image_pixels)
        if warning and not quiet:
            warn(warning)
        return {query.name: cam}, query.parent
    if images is None:
        raise InputError("--queries needs --images DIR (the folder its names are relative to)")
    if camera:
        raise InputError("--camera is for --query; a query list carries its own cameras")
    return read_queries(queries), images


MaxPixelsOpt = typer.Option(100_000_000, "--max-image-pixels", help="Refuse query images with more pixels than "
                                                                    "this (checked before decoding; 0: no limit).")
SceneSamplesOpt = typer.Option(2, "--scene-samples", min=1, help="Subsamples of the scene encoded and matched, their "
                               "matches pooled into one PnP (1: the paper's single encoding; each one more costs an "
                               "encoding and a match per query; docs/network.md). A scene_feats.h5 keeps the samples it has.")
ThresholdOpt = typer.Option(None, "--threshold", help="Coarse confidence threshold (default: the model's; 0 for the "
                            "cpu preset, every mutual nearest neighbour, which PnP needs). 0.05 keeps the most "
                            "confident matches, 80-92 % of them correct on 30-minute models (docs/network.md).")


def _fail(command: str, message: str, code: int) -> None:
    sys.stderr.write(f"gsvisloc {command}: error: {message}\n")
    raise typer.Exit(code)


class Terminated(KeyboardInterrupt):
    """SIGTERM (a cluster's pre-emption, ``kill``) raised like Ctrl-C, so that the same clean stop runs."""


def _on_sigterm(signum, frame):
    raise Terminated()


def _keep_sigterm_handler(command: str) -> None:
    """pycolmap installs glog's failure handler for SIGTERM when it is imported (a stack dump, then death
    without cleanup); import it up front and put ours back. Only where ``main`` installed ours (not under a
    test runner), and not for prep-gs, which never imports pycolmap and stays light."""
    if command == "prep-gs" or signal.getsignal(signal.SIGTERM) is not _on_sigterm:
        return
    import pycolmap  # noqa: F401  (every other command imports it anyway)

    signal.signal(signal.SIGTERM, _on_sigterm)


def _show_warning(quiet: bool):
    def show(message, category, filename, lineno, file=None, line=None):
        if not quiet:
            sys.stderr.write(f"warning: {str(message).splitlines()[0] if str(message) else category.__name__}\n")

    return show


def _interrupt_in(e: BaseException) -> KeyboardInterrupt | None:
    """The Ctrl-C / SIGTERM behind an exception, if any: a signal that lands inside compiled code (a numba
    kernel of the rasterizer) comes out as ``SystemError: ... returned a result with an exception set``,
    with the KeyboardInterrupt as its cause."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def _stop(command: str, e: KeyboardInterrupt) -> None:
    what = "terminated (SIGTERM)" if isinstance(e, Terminated) else "interrupted"
    _fail(command, f"{what}: finished queries are kept; rerun the same command to continue",
          143 if isinstance(e, Terminated) else 130)


def guarded(command: str):
    """Turn InputError into exit 2 with one line, anything else into exit 1 (traceback with --debug);
    Ctrl-C and SIGTERM into a clean stop (130, 143) that keeps finished work."""

    def wrap(fn):
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            from stages.errors import InputError

            try:
                _keep_sigterm_handler(command)
                with warnings.catch_warnings():
                    warnings.showwarning = _show_warning(bool(kwargs.get("quiet")))
                    return fn(*args, **kwargs)
            except (typer.Exit, typer.Abort):
                raise
            except InputError as e:
                _fail(command, str(e).splitlines()[0] if str(e) else type(e).__name__, 2)
            except KeyboardInterrupt as e:
                _stop(command, e)
            except Exception as e:  # noqa: BLE001 - the CLI boundary
                signal_stop = _interrupt_in(e)
                if signal_stop is not None:
                    _stop(command, signal_stop)
                if kwargs.get("debug"):
                    raise
                _fail(command, f"internal error: {type(e).__name__}: {e} (rerun with --debug for the traceback)", 1)

        return inner

    return wrap


def _version(value: bool):
    if value:
        typer.echo(f"gsvisloc {__version__}")
        raise typer.Exit()


@app.callback()
def _main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Print the version and exit.")):
    pass


# The commands live one module per stage (cmd_*.py) and register themselves on ``app``, in pipeline order.
from . import cmd_prep_gs  # noqa: E402,F401  prep-gs
from . import cmd_match  # noqa: E402,F401  encode-scene, match
from . import cmd_pose  # noqa: E402,F401  pnp, evaluate, refine
from . import cmd_localize  # noqa: E402,F401  localize, merge
from . import cmd_demo  # noqa: E402,F401  demo
from . import cmd_train  # noqa: E402,F401  train
from . import cmd_synth  # noqa: E402,F401  synth
from . import cmd_render  # noqa: E402,F401  render
from . import cmd_dataset  # noqa: E402,F401  dataset 7scenes|cambridge|scannetpp


def main() -> None:
    signal.signal(signal.SIGTERM, _on_sigterm)
    app(prog_name="gsvisloc")
