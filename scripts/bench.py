#!/usr/bin/env python3
"""The gsvisloc benchmark harness: run by hand, paste the printed markdown into BENCHMARKS.md.

    python3 scripts/bench.py prep-gs [--gaussians 1000000] [--repeat 3]
    python3 scripts/bench.py all

Each case prints a markdown section with the machine, what was measured and whether the target holds.
Times are wall-clock, best of --repeat, with the file in the page cache (every run reads it once first).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CASES = {}


def case(name):
    def reg(fn):
        CASES[name] = fn
        return fn
    return reg


def machine() -> str:
    cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
               platform.processor())
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB, Python {platform.python_version()}, {platform.system()}"


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def child_peak_rss_mb(cmd: list[str]) -> tuple[float, float]:
    """(wall seconds, peak RSS in MB) of ``cmd`` run as the only child of a fresh Python."""
    probe = ("import resource,subprocess,sys,time,json;t=time.perf_counter();"
             "r=subprocess.run(sys.argv[1:]);w=time.perf_counter()-t;"
             "print(json.dumps([r.returncode,w,resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss]))")
    out = subprocess.run([sys.executable, "-c", probe, *cmd], capture_output=True, text=True, check=True)
    rc, wall, kb = json.loads(out.stdout.strip().splitlines()[-1])
    if rc != 0:
        raise RuntimeError(f"{cmd} exited {rc}: {out.stderr}")
    return wall, kb / 1024


@case("prep-gs")
def bench_prep_gs(args) -> str:
    import numpy as np

    from stages import prep_gs
    from stages.artifacts import sha256_file
    from stages.gaussians import write_ply
    from stages.gaussians.random import random_gaussians

    with tempfile.TemporaryDirectory() as d:
        ply, out = Path(d) / "bench.ply", Path(d) / "scene.h5"
        write_ply(ply, random_gaussians(args.gaussians, sh_degree=3, seed=0))
        size_mb = ply.stat().st_size / 1e6
        np.fromfile(ply, dtype=np.uint8)  # into the page cache
        t_read = best_of(lambda: np.fromfile(ply, dtype=np.uint8), args.repeat)
        cfg = prep_gs.PrepConfig()
        os.environ["GSVISLOC_CACHE_DIR"] = str(Path(d) / "cache")  # a fresh sha256 cache: the first run hashes
        t_first = best_of(lambda: prep_gs.run(cfg, ply, out, overwrite=True), 1)
        t_stage = best_of(lambda: prep_gs.run(cfg, ply, out, overwrite=True), args.repeat)
        os.environ["GSVISLOC_CACHE_DIR"] = "off"
        t_hash = best_of(lambda: sha256_file(ply), args.repeat)
        torch_loaded = "torch" in sys.modules
        gsv = str(Path(sys.executable).with_name("gsvisloc"))
        cli = [gsv if os.path.exists(gsv) else "gsvisloc", "prep-gs", str(ply), "-o", str(out), "--overwrite", "-q"]
        os.environ["GSVISLOC_CACHE_DIR"] = str(Path(d) / "cache")
        runs = [child_peak_rss_mb(cli) for _ in range(args.repeat)]
        t_cli, rss = min(r[0] for r in runs), max(r[1] for r in runs)
        kept = prep_gs.summary(out)["counts"]["num_kept"]
    ratio = t_stage / t_read
    return "\n".join([
        f"### prep-gs, {args.gaussians:,} Gaussians, SH degree 3 ({size_mb:.0f} MB PLY, {kept:,} kept)",
        "",
        "| measure | value | target | holds |",
        "|---|---|---|---|",
        f"| `numpy.fromfile` of the PLY (baseline) | {t_read:.3f} s | | |",
        f"| sha256 of the PLY alone (the scene_id) | {t_hash:.3f} s | | |",
        f"| `stages.prep_gs.run`, first run on the file (hashes it) | {t_first:.3f} s | "
        f"<= 2x baseline ({t_first / t_read:.2f}x) | {'yes' if t_first / t_read <= 2 else 'NO'} |",
        f"| `stages.prep_gs.run`, rerun (sha256 from the cache) | {t_stage:.3f} s | "
        f"<= 2x baseline ({ratio:.2f}x) | {'yes' if ratio <= 2 else 'NO'} |",
        f"| `gsvisloc prep-gs` as a process (incl. interpreter start-up) | {t_cli:.3f} s | | |",
        f"| peak RSS of the process | {rss:.0f} MB | <= file + 300 MB = {size_mb + 300:.0f} MB | "
        f"{'yes' if rss <= size_mb + 300 else 'NO'} |",
        f"| torch imported by prep-gs | {'yes' if torch_loaded else 'no'} | no | {'NO' if torch_loaded else 'yes'} |",
    ])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("case", choices=sorted(CASES) + ["all"])
    ap.add_argument("--gaussians", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    names = sorted(CASES) if args.case == "all" else [args.case]
    print(f"Machine: {machine()}; {time.strftime('%Y-%m-%d')}\n")
    for name in names:
        print(CASES[name](args) + "\n")


if __name__ == "__main__":
    main()
