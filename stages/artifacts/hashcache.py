"""sha256 of large input files, remembered by file identity so that a rerun does not hash again.

A digest is reused only while the file's path, size, inode, device, mtime and ctime (nanoseconds) are all
unchanged; ctime cannot be set back by a user, so any write to the file invalidates the entry. The cache is a
small JSON file in ``$GSVISLOC_CACHE_DIR`` (default ``$XDG_CACHE_HOME/gsvisloc`` or ``~/.cache/gsvisloc``);
``GSVISLOC_CACHE_DIR=off`` disables it. Files under :data:`MIN_BYTES` are always hashed (it costs < 10 ms).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path

from .atomic import atomic_path

MIN_BYTES = 16 << 20
MAX_ENTRIES = 512


def cache_file() -> Path | None:
    d = os.environ.get("GSVISLOC_CACHE_DIR")
    if d == "off":
        return None
    if not d:
        d = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "gsvisloc")
    return Path(d) / "sha256.json"


def _key(path: Path, st: os.stat_result) -> str:
    return f"{path.resolve()}|{st.st_size}|{st.st_ino}|{st.st_dev}|{st.st_mtime_ns}|{st.st_ctime_ns}"


def sha256_file(path: str | Path, chunk: int = 1 << 23) -> str:
    """Hex sha256 of the file's bytes (from the cache when the file is unchanged)."""
    path = Path(path)
    st = path.stat()
    cf = cache_file() if st.st_size >= MIN_BYTES else None
    key = _key(path, st) if cf else None
    if cf:
        with contextlib.suppress(OSError, ValueError):
            hit = json.loads(cf.read_text()).get(key)
            if hit:
                return hit
    h = hashlib.sha256()
    buf = bytearray(chunk)
    view = memoryview(buf)
    with open(path, "rb", buffering=0) as f:
        while n := f.readinto(buf):  # one reused buffer: no allocation per chunk
            h.update(view[:n])
    digest = h.hexdigest()
    if cf:
        with contextlib.suppress(OSError, ValueError):
            try:
                entries = json.loads(cf.read_text())
            except (OSError, ValueError):
                entries = {}
            entries[key] = digest
            entries = dict(list(entries.items())[-MAX_ENTRIES:])
            with atomic_path(cf) as tmp:
                tmp.write_text(json.dumps(entries))
    return digest
