"""Benchmark case ``match`` (registered by scripts/bench.py): per-query match time for both presets at
their network size (cpu 320x240, paper 480x480) against an encoded 100K-Gaussian scene, FLOPs of one forward pass against this CPU's measured fp32
matmul rate (the floor), and the scene encoding time; then the same with encode-scene's default number of scene
subsamples, whose matches the match stage pools (one per sample: a preset that takes all 100K has one)."""
from __future__ import annotations

import time
import warnings


def matmul_gflops(n: int = 2048, repeat: int = 5) -> float:
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    best = min(_timed(lambda: torch.mm(a, b)) for _ in range(repeat))
    return 2 * n**3 / best / 1e9


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def bench_match(args) -> str:
    import numpy as np
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from stages.encode_scene import EncodeConfig
    from stages.gaussians.random import random_gaussians
    from stages.nets.config import preset
    from stages.nets.model import GSVisLoc, prepare_scene

    rate = matmul_gflops()
    g = random_gaussians(100_000, sh_degree=3, seed=0)
    rows = [f"Measured fp32 matmul rate (2048x2048 `torch.mm`, {torch.get_num_threads()} threads): "
            f"{rate:.1f} GFLOP/s.", "",
            "| preset | scene prep (numpy) | scene encoding | N_g | match per query | FLOPs per query | "
            "floor at the matmul rate | target | samples | encoding, all samples | match per query, all samples |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in args.presets.split(","):
        cfg = preset(name)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.manual_seed(0)
            net = GSVisLoc(cfg).eval()
        t = time.perf_counter()
        scene = prepare_scene(g, cfg)
        t_prep = time.perf_counter() - t
        with torch.no_grad():
            t_enc = _timed(lambda: net.encode_scene(scene))
            Q, F, A = net.encode_scene(scene)
            centre = torch.tensor(scene.centre_3)
            img = torch.rand(1, 3, cfg.image_height, cfg.image_width)
            net(img, Q, F, centre, scene.extent, anchor_SA=A)  # warm-up
            reps = args.repeat if name == "cpu" else 1
            t_match = min(_timed(lambda: net(img, Q, F, centre, scene.extent, anchor_SA=A)) for _ in range(reps))
            with FlopCounterMode(display=False) as fc:
                net(img, Q, F, centre, scene.extent, anchor_SA=A)
            flops = fc.get_total_flops()
            k = EncodeConfig().samples if len(g) > cfg.num_gaussians else 1  # as encode-scene decides
            t = time.perf_counter()
            encoded = [net.encode_scene(prepare_scene(g, cfg, seed=s)) for s in range(k)]
            t_enc_k = time.perf_counter() - t
            def match_all():  # as the match stage does: the image encoded once, matched against every sample
                e = net.image_encoder(img)
                return [net(img, q, f, centre, scene.extent, anchor_SA=a, image_features=e) for q, f, a in encoded]

            t_match_k = min(_timed(match_all) for _ in range(reps))
        target = "<= 1.0 s: " + ("yes" if t_match <= 1.0 else "NO") if name == "cpu" else ""
        rows.append(f"| {name} | {t_prep:.2f} s | {t_enc:.2f} s ({len(scene.features_NF):,} Gaussians) | "
                    f"{len(Q):,} | {t_match:.2f} s | {flops / 1e9:.1f} G | {flops / 1e9 / rate:.2f} s | {target} | "
                    f"{k} | {t_enc_k:.2f} s (prep included) | {t_match_k:.2f} s |")
    head = "### match: the GSVisLoc network on the CPU (random weights; speed does not depend on them)"
    notes = ("Match time is one forward pass (image encoder, alignment, coarse and fine matching) for a "
             "query at the preset's network size (cpu 320x240, paper 480x480) against the already encoded "
             "scene; the scene encoding is done once per scene "
             "and cached by `encode-scene`; with several subsamples (`encode-scene --samples`, the default "
             "in the `samples` column) each is encoded once and each query is matched against every one. "
             "FLOPs are counted by `torch.utils.flop_counter` (matmuls, "
             "convolutions, attention).")
    return "\n".join([head, "", *rows, "", notes])


def bench_guided(args) -> str:
    """``localize`` of a scene folder's held-out queries with and without the guided match (no refinement), wall
    time of each stage from the command's own run, per query."""
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    from stages.geometry import read_queries

    scene = Path(args.scene)
    n = len(read_queries(scene / "queries_with_intrinsics.txt"))
    model = ["--model", args.model] if args.model else []
    rows = ["| localize | wall, 1st run | per query |", "|---|---|---|"]
    walls = {}
    with tempfile.TemporaryDirectory() as d:
        for label, flags in (("--no-guided", ["--no-guided"]), ("guided (default)", [])):
            cmd = [sys.executable, "-m", "gsvisloc_cli", "localize", "--scene", str(scene / "scene.ply"), "--queries",
                   str(scene / "queries_with_intrinsics.txt"), "--images", str(scene / "images"), *model,
                   "-o", str(Path(d) / label.split()[0].strip("-")), "--refine-iterations", "0", "-q", *flags]
            t = time.perf_counter()
            subprocess.run(cmd, check=True)
            walls[label] = time.perf_counter() - t
            rows.append(f"| {label} | {walls[label]:.1f} s | {walls[label] / n:.2f} s |")
    extra = walls["guided (default)"] - walls["--no-guided"]
    head = (f"### guided matching: what the second match and PnP cost ({n} queries of {scene.name}, "
            f"model {args.model or 'shipped default'})")
    notes = (f"The guided match and PnP add {extra:.1f} s, {extra / n:.2f} s a query (one more network forward per "
             "scene sample, a depth render at the prior and a PnP); both runs prepare and encode the scene once.")
    return "\n".join([head, "", *rows, "", notes])
