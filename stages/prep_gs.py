"""Stage ``prep-gs``: a 3DGS file -> a checked, filtered, provenance-stamped ``scene.h5``.

Steps (counts of each are stored and reported):
  1. read the INRIA PLY (fast memmap path for binary little-endian) or a .splat file;
  2. drop Gaussians with a non-finite parameter or that are degenerate: a log-scale outside [-80, 80] (a zero
     or overflowing scale) or a zero quaternion (no rotation; the INRIA rasterizer would divide by zero);
  3. keep those whose activated opacity is >= ``min_opacity`` (paper: 0.9);
  4. draw a seeded uniform subsample of at most ``max_gaussians`` (paper: 100K), kept in file order;
  5. write activated parameters, SH (N, K, 3) and source row indices.

This module does not import torch, so that prep-gs stays light in memory and start-up time.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .artifacts import file_input, is_up_to_date, open_h5, read_meta, scene_digest, write_h5
from .errors import InputError
from .gaussians import Gaussians, VertexTable, read_splat, resolve_scene_path
from .gaussians.model import MAX_LOG_SCALE, MIN_QUAT_NORM, degenerate_raw, sigmoid

HIST_BINS = 10


@dataclass(frozen=True)
class PrepConfig:
    min_opacity: float = 0.9
    max_gaussians: int = 100_000  # 0: keep every Gaussian that passes the filter
    seed: int = 0
    chunk_rows: int = 1 << 12  # 1 MB of a SH-3 body: the column checks run in cache

    def __post_init__(self):
        if not 0.0 <= self.min_opacity <= 1.0:
            raise InputError(f"--min-opacity {self.min_opacity} is outside [0, 1]")
        if self.max_gaussians < 0:
            raise InputError(f"--max-gaussians {self.max_gaussians} is negative")
        if self.chunk_rows <= 0:
            raise InputError(f"chunk_rows {self.chunk_rows} must be positive")

    def to_json(self) -> dict:
        d = asdict(self)
        d.pop("chunk_rows")  # does not change the result
        return d


def _scan_ply(table: VertexTable, cfg: PrepConfig, progress) -> tuple[np.ndarray, np.ndarray]:
    """One pass over the body: (usable mask (N,): finite and not degenerate, activated opacity (N,)).

    Chunks are small enough (cfg.chunk_rows) to stay in cache, so the column checks after the row-sum pass
    read no memory again."""
    used = table.layout.used
    op_col, s0, r0 = used.index("opacity"), used.index("scale_0"), used.index("rot_0")  # scale_0..2, rot_0..3 adjacent
    usable = np.empty(table.count, bool)
    opacity = np.empty(table.count, np.float32)
    ones = None
    min_q2 = np.float32(MIN_QUAT_NORM) ** 2
    for start in range(0, table.count, cfg.chunk_rows):
        stop = min(start + cfg.chunk_rows, table.count)
        block = table.block(slice(start, stop))  # (n, U)
        if ones is None:
            ones = np.ones(block.shape[1], np.float32)
        # a row sum is finite iff every entry is (inf, nan, inf - inf propagate); one gemv instead of an
        # isfinite pass: 8x faster. Only sums of entries near 1e38 could overflow: those rows are broken anyway.
        ok = np.isfinite(block @ ones)
        # degenerate rows (degenerate_raw's test) with 1-D column operations: reductions along a row of 3 or 4
        # values cost numpy more than the whole gemv
        with np.errstate(invalid="ignore", over="ignore"):
            big = np.maximum(np.maximum(np.abs(block[:, s0]), np.abs(block[:, s0 + 1])), np.abs(block[:, s0 + 2]))
            q = [block[:, r0 + k] for k in range(4)]
            ok &= (big <= MAX_LOG_SCALE) & (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3] >= min_q2)
        usable[start:stop] = ok
        opacity[start:stop] = sigmoid(block[:, op_col])
        if progress:
            progress(stop, table.count)
    return usable, opacity


def _splat_degenerate(g: Gaussians, rows: np.ndarray) -> np.ndarray:
    """.splat files store linear scales: a zero or negative one is degenerate (its log would be -inf or NaN)."""
    s = g.scales_N3[rows].astype(np.float64)
    positive = s > 0
    log_s = np.where(positive, np.log(np.where(positive, s, 1.0)), np.inf)
    return degenerate_raw(log_s, g.quats_N4[rows])


def _select(finite: np.ndarray, opacity: np.ndarray, cfg: PrepConfig, path: Path,
            degenerate: Callable[[np.ndarray], np.ndarray] | None = None) -> tuple[np.ndarray, dict]:
    """Rows to keep and the counts. ``degenerate(rows) -> (len(rows),) bool``: degenerate Gaussians are dropped
    with the non-finite ones (and counted with them); only opaque candidates are checked (the others are
    filtered out anyway), which saves a pass over the file."""
    n = len(finite)
    opaque = finite & (opacity >= cfg.min_opacity)
    if degenerate is not None:
        cand = np.flatnonzero(opaque)
        bad = cand[degenerate(cand)]
        finite[bad] = False
        opaque[bad] = False
    rows = np.flatnonzero(opaque)
    if len(rows) == 0:
        why = "the file holds no Gaussians" if n == 0 else (
            f"no finite Gaussian has opacity >= {cfg.min_opacity} ({int(finite.sum()):,} finite of {n:,}); "
            "lower --min-opacity")
        raise InputError(f"nothing left after filtering: {why}", path)
    if cfg.max_gaussians and len(rows) > cfg.max_gaussians:
        rng = np.random.default_rng(cfg.seed)
        rows = np.sort(rng.choice(rows, size=cfg.max_gaussians, replace=False))
    # np.histogram's bins over [0, 1] (the last one closed), by bincount: 5x faster on 1M values
    bins = np.minimum((opacity[finite] * HIST_BINS).astype(np.int64), HIST_BINS - 1)
    hist = np.bincount(bins, minlength=HIST_BINS)
    counts = {"num_source": n, "num_finite": int(finite.sum()), "num_nonfinite": int(n - finite.sum()),
              "num_opaque": int(opaque.sum()), "num_kept": int(len(rows))}
    return rows, {**counts, "opacity_hist": hist.astype(np.int64)}


def prepare(config: PrepConfig, scene: str | Path, progress: Callable[[int, int], None] | None = None,
            ) -> tuple[Gaussians, dict, Path]:
    """Read, check and filter a scene: (kept Gaussians, counts, resolved source path)."""
    path = resolve_scene_path(scene)
    if path.suffix.lower() == ".splat":
        g = read_splat(path)
        raw_ok = np.isfinite(g.means_N3).all(1) & np.isfinite(g.scales_N3).all(1)
        rows, counts = _select(raw_ok, g.opacities_N, config, path, lambda r: _splat_degenerate(g, r))
        return g.subset(rows), counts, path
    table = VertexTable(path)
    usable, opacity = _scan_ply(table, config, progress)
    rows, counts = _select(usable, opacity, config, path)
    g = table.gaussians(table.block(rows), rows)
    if g.notes:
        counts["notes"] = g.notes
    return g, counts, path


def run(config: PrepConfig, scene: str | Path, output: str | Path, overwrite: bool = False,
        progress: Callable[[int, int], None] | None = None) -> Path:
    """Write ``output`` (scene.h5) from ``scene`` (.ply, .splat or INRIA output folder); returns its path."""
    output = Path(output)
    src = resolve_scene_path(scene)
    with ThreadPoolExecutor(1) as pool:  # hashing runs beside parsing (BLAKE3 releases the GIL)
        digest = pool.submit(scene_digest, src)
        if not overwrite and output.exists():
            inputs = {"scene_ply": file_input(src, digest.result())}
            if is_up_to_date(output, "scene", config.to_json(), inputs):
                return output
        g, counts, src = prepare(config, src, progress)
        scene_id = digest.result()
    inputs = {"scene_ply": file_input(src, scene_id)}
    write_h5(output, "scene", config=config.to_json(), inputs=inputs, scene_id=scene_id,
             fill=lambda f: _fill(f, g, counts, config))
    return output


def _fill(f, g: Gaussians, counts: dict, cfg: PrepConfig) -> None:
    grp = f.create_group("gaussians")
    grp.create_dataset("means", data=g.means_N3.astype(np.float32))
    grp.create_dataset("quats_wxyz", data=g.quats_N4.astype(np.float32))
    grp.create_dataset("scales", data=g.scales_N3.astype(np.float32))
    grp.create_dataset("opacities", data=g.opacities_N.astype(np.float32))
    grp.create_dataset("sh", data=g.sh_NK3.astype(np.float32))
    grp.create_dataset("source_index", data=g.source_index_N.astype(np.int64))
    lo, hi = g.means_N3.min(0), g.means_N3.max(0)
    rlo, rhi = np.percentile(g.means_N3, [1, 99], axis=0)
    a = grp.attrs
    a["activated"] = "opacities in [0,1] (sigmoid), scales linear (exp), quats_wxyz unit; sh raw coefficients"
    a["sh_degree"] = g.sh_degree
    for key in ("num_source", "num_finite", "num_nonfinite", "num_opaque", "num_kept"):
        a[key] = counts[key]
    a["opacity_hist"] = counts["opacity_hist"]
    a["opacity_hist_edges"] = np.linspace(0.0, 1.0, HIST_BINS + 1)
    a["min_opacity"] = cfg.min_opacity
    a["max_gaussians"] = cfg.max_gaussians
    a["seed"] = cfg.seed
    a["bbox_min"], a["bbox_max"] = lo.astype(np.float64), hi.astype(np.float64)
    a["bbox_robust_min"], a["bbox_robust_max"] = rlo, rhi  # 1st/99th percentiles: outliers and floaters left out
    a["extent_robust"] = float(np.linalg.norm(rhi - rlo))
    a["notes"] = "; ".join(counts.get("notes", []))


def load_scene(path: str | Path, scene_id: str | None = None) -> tuple[Gaussians, dict]:
    """Read a scene.h5: (Gaussians, root metadata with the /gaussians attributes under 'gaussians')."""
    with open_h5(path, "scene", scene_id=scene_id) as f:
        grp = f["gaussians"]
        g = Gaussians(means_N3=grp["means"][...], quats_N4=grp["quats_wxyz"][...], scales_N3=grp["scales"][...],
                      opacities_N=grp["opacities"][...], sh_NK3=grp["sh"][...], source_index_N=grp["source_index"][...])
        meta = read_meta(f)
        meta["gaussians"] = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in grp.attrs.items()}
    return g, meta


def summary(path: str | Path) -> dict:
    """The JSON-ready summary of a scene.h5 (what ``prep-gs`` prints)."""
    import h5py

    with open_h5(path, "scene") as f:
        meta = read_meta(f)
        a = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in f["gaussians"].attrs.items()}
        _ = h5py  # opened through open_h5, which validates the schema
    return {
        "output": str(Path(path)), "scene_id": meta["scene_id"], "source": meta["inputs"]["scene_ply"]["path"],
        "counts": {k: a[k] for k in ("num_source", "num_nonfinite", "num_finite", "num_opaque", "num_kept")},
        "sh_degree": a["sh_degree"], "min_opacity": a["min_opacity"], "max_gaussians": a["max_gaussians"],
        "seed": a["seed"], "bbox_min": a["bbox_min"], "bbox_max": a["bbox_max"],
        "extent_robust": a["extent_robust"],
        "opacity_hist": {"edges": a["opacity_hist_edges"], "counts": a["opacity_hist"]},
        "notes": a.get("notes", ""),
    }
