#!/usr/bin/env python3
"""Fuzz the 3DGS PLY reader for a bounded time: every input must either load or fail with InputError.

Anything else (an IndexError, a MemoryError from an absurd count, a numpy error, a hang) is a bug: the
input is saved under --crashes and the script exits with status 1. The property under test is the CLI
contract: a bad PLY is exit code 2 with one line, never a traceback.

With atheris installed (``pip install atheris``, optional) the reader is fuzzed coverage-guided by
libFuzzer; without it a seeded random-mutation loop over generated PLY files (binary little- and
big-endian, ASCII, SH degrees 0-3, with and without normals, extra properties) does the same job.
Either way the script prints how many inputs it tried:

    python3 scripts/fuzz_ply.py --seconds 60 [--engine auto|atheris|random] [--seed 0]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def seed_corpus(seed: int = 0) -> list[bytes]:
    """Small valid PLY files of every layout the reader accepts."""
    from stages.gaussians import write_ply
    from stages.gaussians.random import random_gaussians

    out = []
    with tempfile.TemporaryDirectory() as d:
        for i, (fmt, degree, normals, n) in enumerate([
                ("binary_little_endian", 0, True, 3), ("binary_little_endian", 1, False, 2),
                ("binary_little_endian", 3, True, 1), ("binary_big_endian", 1, True, 2),
                ("ascii", 0, True, 2), ("ascii", 2, False, 1), ("binary_little_endian", 0, True, 0)]):
            p = write_ply(Path(d) / f"{i}.ply", random_gaussians(n, degree, seed=seed + i), fmt=fmt,
                          with_normals=normals)
            out.append(p.read_bytes())
    head, _, body = out[0].partition(b"end_header\n")  # an extra property and a second element
    extra = head.replace(b"property float x\n", b"property uchar red\nproperty float x\n", 1)
    out.append(extra + b"end_header\n" + bytes(len(body) // 3 + 3))
    out.append(head + b"element face 1\nproperty list uchar int vertex_indices\nend_header\n" + body
               + b"\x03" + bytes(12))
    return out


HEADER_EDITS = [
    (b"element vertex ", b"element vertex 9"), (b"element vertex ", b"element vertex -"),
    (b"property float ", b"property double "), (b"property float ", b"property uchar "),
    (b"property float ", b"property list uchar float "), (b"property float opacity\n", b""),
    (b"property float f_rest_0\n", b""), (b"binary_little_endian", b"binary_big_endian"),
    (b"binary_little_endian", b"ascii"), (b"ascii", b"binary_little_endian"), (b"end_header\n", b""),
    (b"format ", b"format  "), (b"ply\n", b"ply\r\n"), (b"float", b"float32"), (b"\n", b"\ncomment x\n"),
]
SPECIAL = [np.float32(v).tobytes() for v in (np.nan, np.inf, -np.inf, 0.0, -0.0, 1e38, -1e38, 88.8, -200.0)]


def mutate(data: bytes, rng: np.random.Generator, corpus: list[bytes]) -> bytes:
    """One to four random edits: header edits, special floats, byte flips, truncation, insertion, splicing."""
    buf = bytearray(data)
    for _ in range(int(rng.integers(1, 5))):
        op = int(rng.integers(0, 7))
        if op == 0 and buf:  # truncate
            del buf[int(rng.integers(0, len(buf))):]
        elif op == 1:  # header edit
            old, new = HEADER_EDITS[int(rng.integers(0, len(HEADER_EDITS)))]
            i = bytes(buf).find(old)
            if i >= 0:
                buf[i:i + len(old)] = new
        elif op == 2 and len(buf) > 4:  # a special float in the body
            i = int(rng.integers(0, len(buf) - 4))
            buf[i:i + 4] = SPECIAL[int(rng.integers(0, len(SPECIAL)))]
        elif op == 3 and buf:  # flip bytes
            for i in rng.integers(0, len(buf), int(rng.integers(1, 8))):
                buf[int(i)] = int(rng.integers(0, 256))
        elif op == 4:  # insert random bytes
            i = int(rng.integers(0, len(buf) + 1))
            buf[i:i] = rng.integers(0, 256, int(rng.integers(1, 40))).astype(np.uint8).tobytes()
        elif op == 5:  # splice with another seed
            other = corpus[int(rng.integers(0, len(corpus)))]
            i, j = int(rng.integers(0, len(buf) + 1)), int(rng.integers(0, len(other) + 1))
            buf = bytearray(bytes(buf[:i]) + other[j:])
        elif op == 6 and b"element vertex " in buf:  # any count, absurd ones included
            i = bytes(buf).find(b"element vertex ") + len(b"element vertex ")
            j = bytes(buf).find(b"\n", i)
            buf[i:j] = str(int(rng.choice([0, 1, 2, 7, 10 ** 6, 2 ** 31, 2 ** 40, 10 ** 15]))).encode()
    return bytes(buf)


def check_one(data: bytes, path: Path) -> None:
    """The property: load (every column, activated) or raise InputError; nothing else."""
    from stages.errors import InputError
    from stages.gaussians import read_ply

    path.write_bytes(data)
    try:
        g = read_ply(path)
        assert len(g.means_N3) == len(g.opacities_N)
    except InputError as e:
        assert "\n" not in str(e), f"InputError message spans lines: {e!r}"


def _save_crash(crashes: Path, data: bytes, err: BaseException) -> Path:
    import hashlib

    crashes.mkdir(parents=True, exist_ok=True)
    p = crashes / f"crash-{hashlib.sha1(data).hexdigest()[:12]}.ply"
    p.write_bytes(data)
    (p.with_suffix(".txt")).write_text(f"{type(err).__name__}: {err}\n")
    return p


def run_random(seconds: float, seed: int, crashes: Path, workdir: Path) -> int:
    rng = np.random.default_rng(seed)
    corpus = seed_corpus(seed)
    path = workdir / "input.ply"
    tried, end = 0, time.monotonic() + seconds
    while time.monotonic() < end:
        data = mutate(corpus[int(rng.integers(0, len(corpus)))], rng, corpus)
        try:
            check_one(data, path)
        except Exception as e:  # noqa: BLE001 - every other exception is a finding
            print(f"FAIL after {tried + 1} inputs: {type(e).__name__}: {e} -> {_save_crash(crashes, data, e)}")
            return -tried - 1
        tried += 1
    return tried


def run_atheris(seconds: float, seed: int, crashes: Path, workdir: Path) -> int:
    import atheris

    with atheris.instrument_imports():
        import stages.gaussians.ply  # noqa: F401  coverage of the reader guides the mutations
    corpus_dir = workdir / "corpus"
    corpus_dir.mkdir()
    for i, data in enumerate(seed_corpus(seed)):
        (corpus_dir / f"seed{i}.ply").write_bytes(data)
    path = workdir / "input.ply"
    counter = {"n": 0}

    def one(data: bytes) -> None:
        counter["n"] += 1
        check_one(data, path)

    # libFuzzer ends the process at the time limit (no atexit): its final stats give the count of inputs,
    # ``stat::number_of_executed_units``
    args = [sys.argv[0], f"-max_total_time={int(seconds)}", f"-seed={seed + 1}", "-rss_limit_mb=4096",
            f"-artifact_prefix={crashes}/", "-print_final_stats=1", str(corpus_dir)]
    crashes.mkdir(parents=True, exist_ok=True)
    atheris.Setup(args, one)
    atheris.Fuzz()  # exits the process at the time limit
    return counter["n"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--engine", choices=["auto", "atheris", "random"], default="auto")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--crashes", type=Path, default=Path("fuzz-crashes"))
    a = ap.parse_args()
    engine = a.engine
    if engine == "auto":
        try:
            import atheris  # noqa: F401
            engine = "atheris"
        except ImportError:
            engine = "random"
    with tempfile.TemporaryDirectory(dir="/dev/shm" if os.path.isdir("/dev/shm") else None) as d:
        if engine == "atheris":
            run_atheris(a.seconds, a.seed, a.crashes, Path(d))
            return
        t0 = time.monotonic()
        n = run_random(a.seconds, a.seed, a.crashes, Path(d))
    if n < 0:
        sys.exit(1)
    print(f"inputs tried: {n} (random mutation, seed {a.seed}, {time.monotonic() - t0:.0f} s), no failure")


if __name__ == "__main__":
    main()
