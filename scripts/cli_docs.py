#!/usr/bin/env python3
"""Write docs/cli.md, the command-line reference, from the Typer app itself (``--check``: exit 1 when it is stale).

    python3 scripts/cli_docs.py            # (re)writes docs/cli.md
    python3 scripts/cli_docs.py --check    # exit 1 if docs/cli.md differs from what the app gives

For each subcommand, in the order ``gsvisloc --help`` lists them (a group's subcommands after it): its name, its
help text and a table of its arguments and options (flags, type, default, help). Hidden commands and options are
left out, as ``--help`` leaves them out. The text depends on nothing but the app: no terminal width, no
environment, so ``tests/test_docs.py`` can compare it with the committed file.
"""
from __future__ import annotations

import argparse
import inspect
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "docs" / "cli.md"


def _cell(text: str) -> str:
    """One Markdown table cell: one line, pipes escaped."""
    return " ".join(str(text).split()).replace("|", "\\|")


def _help(text: str | None) -> str:
    """A command's docstring as Markdown paragraphs: click's ``\\b`` (no-rewrap) markers become code blocks."""
    if not text:
        return ""
    out, block = [], None
    for para in inspect.cleandoc(text).split("\n\n"):
        lines = para.split("\n")
        if lines[0].strip() == "\b":
            out.append("```\n" + "\n".join(lines[1:]) + "\n```")
        else:
            out.append(" ".join(line.strip() for line in lines))
    del block
    return "\n\n".join(out)


def _type(param, ctx) -> str:
    if getattr(param, "is_flag", False):
        return "flag"
    label = param.display_type(ctx).strip("<>")
    lo, hi = getattr(param, "min", None), getattr(param, "max", None)
    if lo is not None or hi is not None:
        base = param.bare_type()
        label = f"{base} >= {lo}" if hi is None else (f"{base} <= {hi}" if lo is None else f"{base} in [{lo}, {hi}]")
    if getattr(param, "multiple", False):
        label += ", repeatable"
    return label


def _default(param) -> str:
    if param.required:
        return "required"
    value = param.default
    if callable(value):
        return "(computed)"
    if getattr(param, "is_flag", False):
        if param.secondary_opts:
            return f"`{param.opts[0] if value else param.secondary_opts[0]}`"
        return "off" if not value else "on"
    if value is None or value == () or value == []:
        return ""
    if isinstance(value, (list, tuple)):
        return ", ".join(f"`{v}`" for v in value)
    return f"`{value}`"


def _flags(param) -> str:
    from typer.core import TyperArgument

    if isinstance(param, TyperArgument):
        return f"`{param.name.upper()}` (argument)"
    names = [*param.opts, *param.secondary_opts]
    return ", ".join(f"`{n}`" for n in names)


def _command(lines: list[str], path: list[str], cmd, ctx) -> None:
    lines += [f"## `gsvisloc {' '.join(path)}`", ""]
    text = _help(cmd.help)
    if text:
        lines += [text, ""]
    params = [p for p in cmd.params if not getattr(p, "hidden", False)]
    if params:
        lines += ["| flags | type | default | help |", "|---|---|---|---|"]
        for p in params:
            lines.append(f"| {_cell(_flags(p))} | {_cell(_type(p, ctx))} | {_cell(_default(p))} | "
                         f"{_cell(getattr(p, 'help', None) or '')} |")
        lines.append("")


def _walk(lines: list[str], path: list[str], cmd, ctx) -> None:
    import typer._click.core as click_core

    if hasattr(cmd, "commands"):  # a group: its own help, then each subcommand
        if path:
            lines += [f"## `gsvisloc {' '.join(path)}`", ""]
            text = _help(cmd.help)
            if text:
                lines += [text, ""]
            lines += ["Subcommands: " + ", ".join(f"`{n}`" for n in cmd.list_commands(ctx)
                                                  if not cmd.get_command(ctx, n).hidden) + ".", ""]
        for name in cmd.list_commands(ctx):
            sub = cmd.get_command(ctx, name)
            if sub is None or sub.hidden:
                continue
            _walk(lines, [*path, name], sub, click_core.Context(sub, info_name=name, parent=ctx))
    else:
        _command(lines, path, cmd, ctx)


def render() -> str:
    """The Markdown text of docs/cli.md."""
    import typer.main
    import typer._click.core as click_core

    from gsvisloc_cli.app import app

    root = typer.main.get_command(app)
    ctx = click_core.Context(root, info_name="gsvisloc")
    lines = ["# Command-line reference", "",
             "Generated from the Typer app by `python3 scripts/cli_docs.py`; do not edit by hand "
             "(`tests/test_docs.py` fails when this file is stale). `gsvisloc CMD --help` prints the same.", "",
             "## `gsvisloc`", "", _help(root.help), "",
             "Commands: " + ", ".join(f"`{n}`" for n in root.list_commands(ctx)
                                      if not root.get_command(ctx, n).hidden) + ".", ""]
    _walk(lines, [], root, ctx)
    return "\n".join(lines).rstrip("\n") + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 when docs/cli.md differs from the app")
    a = ap.parse_args()
    text = render()
    if a.check:
        if not OUT.exists() or OUT.read_text() != text:
            print(f"{OUT.relative_to(ROOT)} is stale: run python3 scripts/cli_docs.py", file=sys.stderr)
            return 1
        return 0
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(text)
    print(f"wrote {OUT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
