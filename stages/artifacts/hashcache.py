"""Digests of large input files (sha256, BLAKE3), remembered by file identity so that a rerun does not hash again.

A scene's ``scene_id`` is :func:`scene_digest`: ``"blake3:" + hex`` of the source file's bytes (BLAKE3,
multithreaded over a memory map: 0.022 s for a 248 MB PLY on 2 cores where sha256 takes 0.18 s). Artifacts written before
it carry a bare hex sha256 as their id; :func:`id_algorithm` tells which, and a scene is compared with such an
artifact by hashing it with that artifact's algorithm, so same bytes still means same id.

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


ALGORITHMS = ("blake3", "sha256")
SCENE_ID_ALGORITHM = "blake3"


def cache_file(algorithm: str = "sha256") -> Path | None:
    d = os.environ.get("GSVISLOC_CACHE_DIR")
    if d == "off":
        return None
    if not d:
        d = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "gsvisloc")
    return Path(d) / f"{algorithm}.json"


def _key(path: Path, st: os.stat_result) -> str:
    return f"{path.resolve()}|{st.st_size}|{st.st_ino}|{st.st_dev}|{st.st_mtime_ns}|{st.st_ctime_ns}"


def _sha256(path: Path, chunk: int = 1 << 23) -> str:
    h = hashlib.sha256()
    buf = bytearray(chunk)
    view = memoryview(buf)
    with open(path, "rb", buffering=0) as f:
        while n := f.readinto(buf):  # one reused buffer: no allocation per chunk
            h.update(view[:n])
    return h.hexdigest()


def _blake3(path: Path) -> str:
    from blake3 import blake3

    h = blake3(max_threads=blake3.AUTO)
    if path.stat().st_size:
        h.update_mmap(str(path))  # memory-mapped, hashed by all cores
    return h.hexdigest()


def digest_file(path: str | Path, algorithm: str = "sha256") -> str:
    """Hex digest of the file's bytes by ``algorithm`` (from the cache when the file is unchanged)."""
    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown digest algorithm {algorithm!r}")
    path = Path(path)
    st = path.stat()
    cf = cache_file(algorithm) if st.st_size >= MIN_BYTES else None
    key = _key(path, st) if cf else None
    if cf:
        with contextlib.suppress(OSError, ValueError):
            hit = json.loads(cf.read_text()).get(key)
            if hit:
                return hit
    digest = _blake3(path) if algorithm == "blake3" else _sha256(path)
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


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of the file's bytes (model ids, provenance of inputs other than the scene)."""
    return digest_file(path, "sha256")


def id_algorithm(scene_id: str) -> str:
    """The algorithm of a scene_id: ``blake3:<hex>`` or, as artifacts before BLAKE3 wrote it, bare sha256 hex."""
    return scene_id.split(":", 1)[0] if ":" in scene_id else "sha256"


def scene_digest(path: str | Path, algorithm: str = SCENE_ID_ALGORITHM) -> str:
    """The scene_id of a source file: ``blake3:<hex>`` (or bare sha256 hex when asked for the old form)."""
    hexd = digest_file(path, algorithm)
    return hexd if algorithm == "sha256" else f"{algorithm}:{hexd}"
