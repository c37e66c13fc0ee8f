"""Errors that the command line turns into exit code 2 with one line.

Every fault in user input (a file, a flag, an artifact) is raised as :class:`InputError` whose message
names the file and the fault in one line. Anything else is an internal error (exit 1).
"""
from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad input or usage: the CLI prints ``str(err)`` on one line and exits with code 2."""

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        super().__init__(f"{path}: {message}" if path is not None else message)
