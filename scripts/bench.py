#!/usr/bin/env python3
"""The gsvisloc benchmark harness: run by hand, paste the printed markdown into BENCHMARKS.md.

    python3 scripts/bench.py prep-gs [--gaussians 1000000] [--repeat 3]
    python3 scripts/bench.py train-step --scene DIR [--train-gaussians 80000] [--variant KEY=VALUE ...]
    python3 scripts/bench.py guided --scene DIR [--model CKPT]
    python3 scripts/bench.py render-map
    python3 scripts/bench.py localize --scene DIR --model CKPT [--set other-path] [--baseline REV] [--variant K=V]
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
    from stages.artifacts import scene_digest, sha256_file
    from stages.gaussians import write_ply
    from stages.gaussians.random import random_gaussians

    with tempfile.TemporaryDirectory() as d:
        ply, out = Path(d) / "bench.ply", Path(d) / "scene.h5"
        write_ply(ply, random_gaussians(args.gaussians, sh_degree=3, seed=0))
        size_mb = ply.stat().st_size / 1e6
        np.fromfile(ply, dtype=np.uint8)  # into the page cache
        t_read = best_of(lambda: np.fromfile(ply, dtype=np.uint8), args.repeat)
        cfg = prep_gs.PrepConfig()
        outs = iter(Path(d) / f"scene{i}.h5" for i in range(1000))  # a new output each time, as for a new scene
        caches = iter(Path(d) / f"cache{i}" for i in range(1000))

        def first_run():  # a fresh digest cache each time: every one of these runs hashes the file
            os.environ["GSVISLOC_CACHE_DIR"] = str(next(caches))
            prep_gs.run(cfg, ply, next(outs))

        t_first = best_of(first_run, args.repeat)
        os.environ["GSVISLOC_CACHE_DIR"] = str(Path(d) / "cache")
        prep_gs.run(cfg, ply, next(outs))  # fills this cache
        t_stage = best_of(lambda: prep_gs.run(cfg, ply, next(outs)), args.repeat)
        os.environ["GSVISLOC_CACHE_DIR"] = "off"
        t_hash = best_of(lambda: scene_digest(ply), args.repeat)
        t_sha = best_of(lambda: sha256_file(ply), args.repeat)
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
        f"| BLAKE3 of the PLY alone (the scene_id; all cores, memory-mapped) | {t_hash:.3f} s | | |",
        f"| sha256 of the PLY alone (the scene_id before BLAKE3) | {t_sha:.3f} s | | |",
        f"| `stages.prep_gs.run`, first run on the file (hashes it) | {t_first:.3f} s | "
        f"<= 2x baseline ({t_first / t_read:.2f}x) | {'yes' if t_first / t_read <= 2 else 'NO'} |",
        f"| `stages.prep_gs.run`, again on the same PLY (digest from the cache) | {t_stage:.3f} s | "
        f"<= 2x baseline ({ratio:.2f}x) | {'yes' if ratio <= 2 else 'NO'} |",
        f"| `gsvisloc prep-gs` as a process (incl. interpreter start-up) | {t_cli:.3f} s | | |",
        f"| peak RSS of the process | {rss:.0f} MB | <= file + 300 MB = {size_mb + 300:.0f} MB | "
        f"{'yes' if rss <= size_mb + 300 else 'NO'} |",
        f"| torch imported by prep-gs | {'yes' if torch_loaded else 'no'} | no | {'NO' if torch_loaded else 'yes'} |",
    ])


def _raster_view(n: int, width: int, sh_degree: int = 3):
    """n random Gaussians in a 2-unit cube seen from 3 units away (all inside the view at 640x480, f = 525)."""
    import numpy as np

    from stages.gaussians.random import random_gaussians
    from stages.geometry import parse_camera

    height = width * 3 // 4
    f = 525.0 * width / 640
    cam = parse_camera(f"PINHOLE {width} {height} {f} {f} {width / 2} {height / 2}")
    pose = np.hstack([np.eye(3), [[0.0], [0.0], [3.0]]])
    return random_gaussians(n, sh_degree=sh_degree, seed=0, extent=2.0), cam, pose


def torch_tile_composite(p, width: int, height: int, background_3, tiles):
    """The baseline: a Python loop over tiles, each composited with dense torch ops.

    Per tile: alpha (G, P) for its G depth-sorted Gaussians and P pixels, the same skip and stop rules
    (cumprod of 1 - alpha; T only falls, so 'before the stop' is T_after >= 1e-4), weights alpha * T_before.
    Returns {tile: (rgb (P, 3), alpha (P,))}.
    """
    import numpy as np
    import torch

    xy, conic = torch.from_numpy(p.xy_N2), torch.from_numpy(p.conic_N3)
    opac, rgb = torch.from_numpy(p.opac_N), torch.from_numpy(p.rgb_N3)
    bg = torch.as_tensor(np.asarray(background_3, np.float32))
    out = {}
    for tile in tiles:
        x0, y0 = (tile % p.tiles_x) * 16, (tile // p.tiles_x) * 16
        jj, ii = torch.meshgrid(torch.arange(y0, min(y0 + 16, height)), torch.arange(x0, min(x0 + 16, width)),
                                indexing="ij")
        pix = torch.stack([ii.reshape(-1), jj.reshape(-1)], 1).float() + 0.5  # (P, 2)
        ids = torch.from_numpy(p.ids_I[p.offsets_T[tile]:p.offsets_T[tile + 1]].astype(np.int64))
        d = xy[ids][:, None, :] - pix[None]  # (G, P, 2)
        c = conic[ids]  # (G, 3)
        power = -0.5 * (c[:, :1] * d[..., 0] ** 2 + c[:, 2:] * d[..., 1] ** 2) - c[:, 1:2] * d[..., 0] * d[..., 1]
        alpha = torch.clamp_max(opac[ids, None] * torch.exp(power), 0.99)  # (G, P)
        alpha = torch.where((power <= 0) & (alpha >= 1 / 255), alpha, torch.zeros(()))
        t_after = torch.cumprod(1 - alpha, 0)
        t_before = torch.cat([torch.ones_like(t_after[:1]), t_after[:-1]], 0)
        w = alpha * t_before * (t_after >= 1e-4)  # (G, P)
        a = w.sum(0)
        out[tile] = ((w.T @ rgb[ids]) + (1 - a)[:, None] * bg, a)
    return out


_RASTER_CHILD = """
import sys, time, numpy as np
sys.path.insert(0, {root!r}); sys.argv = ["bench"]
t0 = time.perf_counter()
from stages.raster import render
t1 = time.perf_counter()
sys.path.insert(0, {scripts!r}); from bench import _raster_view
g, cam, pose = _raster_view({n}, {width})
t2 = time.perf_counter(); render(g, cam, pose); t3 = time.perf_counter(); render(g, cam, pose); t4 = time.perf_counter()
print(t1 - t0, t3 - t2, t4 - t3)
"""


@case("raster")
def bench_raster(args) -> str:
    import numpy as np

    from stages.raster import cpu, kernels, render

    def child(n: int, width: int, cache_dir: str) -> list[float]:
        """(import seconds, first render, second render) in a fresh process using numba cache ``cache_dir``."""
        code = _RASTER_CHILD.format(root=str(ROOT), scripts=str(ROOT / "scripts"), n=n, width=width)
        env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
        return [float(v) for v in out.stdout.split()]

    def child_rss(n: int, width: int) -> float:
        code = _RASTER_CHILD.format(root=str(ROOT), scripts=str(ROOT / "scripts"), n=n, width=width)
        return child_peak_rss_mb([sys.executable, "-c", code])[1]

    load0 = os.getloadavg()[0]
    # compile vs cached vs warm: children with a fresh numba cache, then with the one they filled
    with tempfile.TemporaryDirectory() as d:
        imp, first_compile, warm_c = child(1000, 640, d)
        _, first_cached, _ = child(1000, 640, d)
    rows = []
    g, cam, pose = _raster_view(300_000, 640)
    K, R, t = np.asarray(cam.calibration_matrix()), pose[:, :3], pose[:, 3]
    render(g, cam, pose, backend="cpu")  # warm-up
    t_fast = best_of(lambda: render(g, cam, pose, backend="cpu"), args.repeat)
    t_proj = best_of(lambda: cpu.project_and_bin(g, K, R, t, 640, 480), args.repeat)
    p = cpu.project_and_bin(g, K, R, t, 640, 480)
    in_view = float((p.rect_N4[:, 2] > p.rect_N4[:, 0]).mean())
    # the torch baseline on every 8th tile, extrapolated to all tiles by their share of tile-Gaussian pairs
    num_tiles = p.tiles_x * p.tiles_y
    tiles = list(range(0, num_tiles, 8))
    t0 = time.perf_counter()
    base = torch_tile_composite(p, 640, 480, (0, 0, 0), tiles)
    t_base_part = time.perf_counter() - t0
    pairs = np.diff(p.offsets_T)
    share = pairs[tiles].sum() / pairs.sum()
    t_base = t_base_part / share
    ref = render(g, cam, pose, backend="cpu")
    diff = max(float(np.abs(base[k][0].numpy() - ref.rgb_HW3[(k // p.tiles_x) * 16:(k // p.tiles_x) * 16 + 16,
                                                               (k % p.tiles_x) * 16:(k % p.tiles_x) * 16 + 16]
                               .reshape(-1, 3)).max()) for k in tiles)
    speedup = (t_proj + t_base) / t_fast
    rss300, rss1m = child_rss(300_000, 640), child_rss(1_000_000, 640)
    rows += [
        f"### Rasterizer (`stages.raster.render`, CPU numba backend, {kernels.TILE}x{kernels.TILE} tiles)",
        "",
        f"Scene: `random_gaussians(n, sh_degree=3, seed=0, extent=2)` seen from 3 units, f = 525 px at 640x480 "
        f"({100 * in_view:.1f}% of the 300K Gaussians reach a tile; {len(p.ids_I):,} tile-Gaussian pairs). "
        f"Best of {args.repeat} after a warm-up.",
        "",
        "| measure | value | target | holds |",
        "|---|---|---|---|",
        f"| render 300K @ 640x480 | {t_fast:.3f} s | <= 1.0 s | {'yes' if t_fast <= 1.0 else 'NO'} |",
        f"| of which projection + sort + binning | {t_proj:.3f} s | | |",
        f"| per-tile torch compositing loop (baseline; {len(tiles)} of {num_tiles} tiles run, "
        f"{100 * share:.1f}% of the pairs, extrapolated) + the same projection | {t_proj + t_base:.2f} s | | |",
        f"| speed-up over the baseline | {speedup:.1f}x | >= 10x | {'yes' if speedup >= 10 else 'NO'} |",
        f"| baseline vs fast path on the tiles run (max abs rgb difference) | {diff:.1e} | | |",
        f"| peak RSS of a process rendering 300K @ 640x480 (incl. the scene) | {rss300:.0f} MB | < 2048 MB | "
        f"{'yes' if rss300 < 2048 else 'NO'} |",
        f"| peak RSS of a process rendering 1M @ 640x480 | {rss1m:.0f} MB | < 2048 MB | "
        f"{'yes' if rss1m < 2048 else 'NO'} |",
        f"| `from stages.raster import render`, fresh process (numba loads at the first render) | {imp:.2f} s | | |",
        f"| first render in a process, numba cache empty (import numba + JIT compile) | {first_compile:.2f} s | | |",
        f"| first render in a process, numba cache filled (import numba + load) | {first_cached:.2f} s | | |",
        f"| a later render of the same 1K-Gaussian view | {warm_c * 1000:.0f} ms | | |",
        "",
        "| Gaussians | resolution | time | pairs |",
        "|---|---|---|---|",
    ]
    for n, width in [(100_000, 640), (300_000, 640), (1_000_000, 640), (300_000, 320), (300_000, 1280)]:
        g, cam, pose = _raster_view(n, width)
        render(g, cam, pose, backend="cpu")
        tt = best_of(lambda: render(g, cam, pose, backend="cpu"), args.repeat)
        K, R, t = np.asarray(cam.calibration_matrix()), pose[:, :3], pose[:, 3]
        pairs = len(cpu.project_and_bin(g, K, R, t, cam.width, cam.height).ids_I)
        rows.append(f"| {n:,} | {cam.width}x{cam.height} | {tt:.3f} s | {pairs:,} |")
    rows += ["", f"1-minute load average before / after this case: {load0:.2f} / {os.getloadavg()[0]:.2f} (2 cores: "
             "other work on the machine shows up directly in these times)."]
    return "\n".join(rows)


@case("match")
def _bench_match(args) -> str:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_match import bench_match

    return bench_match(args)


@case("guided")
def _bench_guided(args) -> str:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_match import bench_guided

    return bench_guided(args)


@case("pnp")
def _bench_pnp(args) -> str:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_pose import bench_pnp

    return bench_pnp(args)


@case("pnp-visibility")
def _bench_pnp_visibility(args) -> str:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_pose import bench_pnp_visibility

    return bench_pnp_visibility(args)


@case("refine")
def _bench_refine(args) -> str:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_pose import bench_refine

    return bench_refine(args)


@case("render-map")
def _bench_render_map(args) -> str:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_pose import bench_render_map

    return bench_render_map(args)


@case("localize")
def _bench_localize(args) -> str:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_localize import bench_localize

    return bench_localize(args)


@case("train-step")
def _bench_train_step(args) -> str:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_train import bench_train_step

    return bench_train_step(args)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("case", choices=sorted(CASES) + ["all"])
    ap.add_argument("--gaussians", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--presets", default="cpu,paper", help="match case: which model presets")
    ap.add_argument("--scene", help="train-step case: the scene folder to train on; guided case: the scene folder "
                         "whose held-out queries are localized")
    ap.add_argument("--model", help="guided case: the checkpoint (default: the shipped model)")
    ap.add_argument("--train-gaussians", type=int, help="train-step case: Gaussians in (default: the cpu preset's; another number is "
                         "another model input, so every column starts from random weights and trains the first "
                         "KPConv stage, as `train` would)")
    ap.add_argument("--variant", action="append", metavar="KEY=VALUE[,KEY=VALUE]",
                    help="train-step case: also time the step with these settings (as `gsvisloc train --set` "
                         "takes them); localize case: also run with these LocalizeConfig fields; repeat for several")
    ap.add_argument("--set", help="localize case: the scene's query set (other-path, same-path, query; default: the "
                    "first it has)")
    ap.add_argument("--baseline", metavar="REV", help="localize case: also run the chain of this git revision "
                    "(a worktree), first, in the same run")
    args = ap.parse_args()
    needs_scene = ("train-step", "guided", "localize")
    names = [n for n in sorted(CASES) if n not in needs_scene or args.scene] if args.case == "all" else [args.case]
    print(f"Machine: {machine()}; {time.strftime('%Y-%m-%d')}\n")
    for name in names:
        print(CASES[name](args) + "\n")


if __name__ == "__main__":
    main()
