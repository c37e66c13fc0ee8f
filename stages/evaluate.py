"""Stage ``evaluate``: estimated poses against ground truth, scored as the field does.

Translation error = distance between camera centres (scene units; reported in cm with ``units_per_metre``),
rotation error = angle of R_gt^T R_est in degrees. A query that is missing or failed counts as an infinite
error. Recall at (t, r) counts errors strictly below both thresholds.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .errors import InputError

# (cm, degrees): the paper's and 7-Scenes' thresholds, then hloc's (25 cm, 2), (50 cm, 5), (5 m, 10)
THRESHOLDS = [(1, 1), (2, 2), (5, 5), (10, 5), (25, 2), (50, 5), (500, 10)]


@dataclass(frozen=True)
class EvalConfig:
    units_per_metre: float = 1.0  # scene units in one metre (1 for metric scenes)

    def to_json(self) -> dict:
        return asdict(self)


def pose_errors(est_34: np.ndarray, gt_34: np.ndarray) -> tuple[float, float]:
    """(centre distance in scene units, rotation angle in degrees) between two cam_from_world (3, 4)."""
    Re, te, Rg, tg = est_34[:, :3], est_34[:, 3], gt_34[:, :3], gt_34[:, 3]
    ce, cg = -Re.T @ te, -Rg.T @ tg
    cos = np.clip((np.trace(Rg.T @ Re) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(ce - cg)), float(np.degrees(np.arccos(cos)))


def load_gt(path: str | Path) -> dict[str, np.ndarray]:
    """Ground-truth cam_from_world (3, 4) by name from a COLMAP model folder, an hloc poses file or a
    nerfstudio / instant-ngp transforms.json."""
    path = Path(path)
    if path.is_dir():
        import pycolmap

        try:
            rec = pycolmap.Reconstruction(str(path))
        except Exception as e:  # noqa: BLE001 - pycolmap raises plain RuntimeError/ValueError
            raise InputError(f"not a COLMAP model ({e})", path) from None
        return {img.name: np.asarray(img.cam_from_world().matrix(), np.float64) for img in rec.images.values()}
    if path.suffix == ".json":
        from .geometry.nerfstudio import read_transforms

        return {name: cam_from_world for name, (cam_from_world, _) in read_transforms(path).items()}
    from .geometry import read_poses

    return {n: np.asarray(r.matrix(), np.float64) for n, r in read_poses(path).items()}


def load_estimates(path: str | Path) -> dict[str, np.ndarray | None]:
    """Estimated poses by name (None for a query stored as failed) from poses.h5 / refined.h5 or hloc text."""
    import h5py

    path = Path(path)
    if path.is_file() and h5py.is_hdf5(path):
        from .pnp import read_results

        return {n: r["cam_from_world"] if r["success"] else None for n, r in read_results(path).items()}
    from .geometry import read_poses

    return {n: np.asarray(r.matrix(), np.float64) for n, r in read_poses(path).items()}


def evaluate(estimates: dict, gt: dict, names: list[str], cfg: EvalConfig) -> dict:
    """Errors and recalls over ``names`` (each must be in ``gt``)."""
    missing_gt = [n for n in names if n not in gt]
    if missing_gt:
        raise InputError(f"{len(missing_gt)} queries have no ground truth, e.g. {missing_gt[0]!r}")
    t_cm, r_deg, per_query = [], [], {}
    for n in names:
        est = estimates.get(n)
        if est is None:
            t, r = np.inf, np.inf
        else:
            t, r = pose_errors(np.asarray(est)[:3], gt[n][:3])
            t = t * 100.0 / cfg.units_per_metre
        t_cm.append(t)
        r_deg.append(r)
        per_query[n] = {"t_cm": t, "r_deg": r, "localized": est is not None}
    t_cm, r_deg = np.array(t_cm), np.array(r_deg)
    recalls = {f"{tc}cm_{rd}deg": float(np.mean((t_cm < tc) & (r_deg < rd))) if len(names) else 0.0
               for tc, rd in THRESHOLDS}
    return {"num_queries": len(names), "num_localized": int(sum(q["localized"] for q in per_query.values())),
            "median_t_cm": float(np.median(t_cm)) if len(names) else float("nan"),
            "median_r_deg": float(np.median(r_deg)) if len(names) else float("nan"),
            "recall": recalls, "per_query": per_query}


def run(config: EvalConfig, estimates: str | Path, gt: str | Path, output: str | Path | None = None,
        queries: str | Path | list[str] | None = None, plot: str | Path | None = None, scene_name: str = "scene"
        ) -> dict:
    """Evaluate; write metrics.json (and a CDF plot) when asked.

    The queries scored are ``queries`` (an hloc list or poses file, or a list of names) when given. Without it
    they are every query of an hloc ground-truth file, as hloc scores: a query without an estimate, or listed
    only as a ``# name: ...`` failure comment, is a failure. A COLMAP model or transforms.json ground truth
    holds the training views too, so there the queries are those of the estimates, and ``metrics['query_set']``
    (printed by the CLI) says so."""
    est = load_estimates(estimates)
    truth = load_gt(gt)
    notes = []
    if queries is not None:
        names = sorted(queries) if isinstance(queries, (list, tuple, set)) else sorted(_names_of(Path(queries)))
        query_set = f"the {len(names)} queries given"
    elif _is_hloc_text(Path(gt)):
        names = sorted(truth)
        query_set = f"every query of the ground truth ({len(names)})"
        extra = sorted(set(est) - set(truth))
        if extra:
            notes.append(f"{len(extra)} estimates have no ground truth and are not scored, e.g. {extra[0]!r}")
    else:
        names = sorted(est)
        query_set = (f"the {len(names)} queries of the estimates (a COLMAP or transforms.json ground truth holds "
                     f"training views too; pass --queries to count missing queries as failures)")
    metrics = evaluate(est, truth, names, config)
    metrics.update(scene=scene_name, estimates=str(estimates), ground_truth=str(gt), config=config.to_json(),
                   query_set=query_set, num_missing=sum(1 for n in names if n not in est), notes=notes)
    if output is not None:
        from .artifacts import atomic_path

        with atomic_path(Path(output)) as tmp:
            tmp.write_text(json.dumps(_json_safe(metrics), indent=2, sort_keys=True))
    if plot is not None:
        from .viz import error_cdf_plot

        error_cdf_plot(metrics, plot)
    return metrics


def _is_hloc_text(path: Path) -> bool:
    return path.is_file() and path.suffix != ".json"


def _names_of(path: Path) -> list[str]:
    names = []
    for line in path.read_text().splitlines():
        s = line.strip()
        if s and not s.startswith("#"):
            names.append(s.split()[0])
    return names


def _json_safe(o):
    if isinstance(o, dict):
        return {k: _json_safe(v) for k, v in o.items()}
    if isinstance(o, float) and not np.isfinite(o):
        return None if np.isnan(o) else "inf"
    return o


def paper_row(m: dict) -> str:
    """The paper's table cell: median ``cm/deg`` and recall at 5 cm / 5 deg."""
    return f"{m['median_t_cm']:.2g}/{m['median_r_deg']:.2g}  ({100 * m['recall']['5cm_5deg']:.1f}% < 5cm,5deg)"
