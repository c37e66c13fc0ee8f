"""The ``gsvisloc`` command line: thin Typer wrappers around ``stages.<stage>.run``.

Exit codes: 0 success, 2 bad input or usage (one line naming the file and the fault), 1 internal error
(traceback only with --debug). Tables and progress go to stderr; ``--json`` writes a summary to stdout.
"""
from __future__ import annotations

import functools
import sys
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


def _fail(command: str, message: str, code: int) -> None:
    sys.stderr.write(f"gsvisloc {command}: error: {message}\n")
    raise typer.Exit(code)


def guarded(command: str):
    """Turn InputError into exit 2 with one line, anything else into exit 1 (traceback with --debug)."""

    def wrap(fn):
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            from stages.errors import InputError

            try:
                return fn(*args, **kwargs)
            except (typer.Exit, typer.Abort):
                raise
            except InputError as e:
                _fail(command, str(e).splitlines()[0] if str(e) else type(e).__name__, 2)
            except KeyboardInterrupt:
                _fail(command, "interrupted", 130)
            except Exception as e:  # noqa: BLE001 - the CLI boundary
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


def main() -> None:
    app(prog_name="gsvisloc")
