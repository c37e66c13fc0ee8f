"""Pictures for a person to check: the error CDF of evaluate (drawn with OpenCV, no plotting library)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _panel(errors: np.ndarray, xmax: float, label: str, w: int = 520, h: int = 380) -> np.ndarray:
    import cv2

    img = np.full((h, w, 3), 255, np.uint8)
    x0, y0, x1, y1 = 60, h - 50, w - 20, 20  # plot box: left, bottom, right, top
    cv2.rectangle(img, (x0, y1), (x1, y0), (0, 0, 0), 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for k in range(6):  # ticks
        fx = x0 + (x1 - x0) * k / 5
        cv2.line(img, (int(fx), y0), (int(fx), y0 + 5), (0, 0, 0), 1)
        cv2.putText(img, f"{xmax * k / 5:g}", (int(fx) - 12, y0 + 20), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        fy = y0 - (y0 - y1) * k / 5
        cv2.line(img, (x0 - 5, int(fy)), (x0, int(fy)), (0, 0, 0), 1)
        cv2.putText(img, f"{20 * k}%", (x0 - 45, int(fy) + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, label, (x0 + 10, h - 10), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    e = np.sort(errors[np.isfinite(errors)])
    n = max(len(errors), 1)
    if len(e):
        xs = np.concatenate([[0.0], np.repeat(np.minimum(e, xmax), 2), [xmax]])
        ys = np.concatenate([[0.0, 0.0], np.repeat(np.arange(1, len(e) + 1) / n, 2)[:-1], [len(e) / n]])
        pts = np.stack([x0 + xs / xmax * (x1 - x0), y0 - ys * (y0 - y1)], 1).round().astype(np.int32)
        cv2.polylines(img, [pts], False, (200, 80, 0), 2, cv2.LINE_AA)
    return img


def error_cdf_plot(metrics: dict, path: str | Path, t_max_cm: float = 50.0, r_max_deg: float = 10.0) -> Path:
    """Two panels: fraction of queries with translation error below x cm, and rotation error below x degrees."""
    import cv2

    from .artifacts import atomic_path

    q = metrics["per_query"].values()
    t = np.array([v["t_cm"] for v in q], np.float64)
    r = np.array([v["r_deg"] for v in q], np.float64)
    img = np.concatenate([_panel(t, t_max_cm, "translation error (cm)"), _panel(r, r_max_deg, "rotation error (deg)")], 1)
    title = f"{metrics.get('scene', '')}: {metrics['num_queries']} queries, median {metrics['median_t_cm']:.3g} cm / " \
            f"{metrics['median_r_deg']:.3g} deg"
    img = np.concatenate([np.full((30, img.shape[1], 3), 255, np.uint8), img], 0)
    cv2.putText(img, title, (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    path = Path(path)
    with atomic_path(path) as tmp:
        ok, buf = cv2.imencode(".png", img)
        tmp.write_bytes(buf.tobytes())
    return path


def _reproj_colours(err_px: np.ndarray) -> np.ndarray:
    """BGR per match: green below 2 px, yellow below 8 px, red beyond (or behind the camera)."""
    c = np.tile(np.array([[0, 0, 255]], np.uint8), (len(err_px), 1))
    c[err_px < 8] = (0, 220, 255)
    c[err_px < 2] = (0, 200, 0)
    return c


def match_overlay(rgb_HW3: np.ndarray, kp_M2: np.ndarray, X_M3: np.ndarray, camera, pose_34: np.ndarray) -> np.ndarray:
    """The query (BGR) with its matches as dots coloured by reprojection error under ``pose_34``."""
    import cv2

    img = np.ascontiguousarray(rgb_HW3[:, :, ::-1])
    if len(kp_M2):
        Xc = X_M3 @ pose_34[:, :3].T + pose_34[:, 3]
        err = np.full(len(kp_M2), np.inf)
        front = Xc[:, 2] > 1e-6
        if front.any():
            err[front] = np.linalg.norm(camera.img_from_cam(Xc[front]) - kp_M2[front], axis=1)
        for (u, v), col in zip(kp_M2 - 0.5, _reproj_colours(err)):  # back to OpenCV's integer pixel centres
            cv2.circle(img, (int(round(u)), int(round(v))), 2, tuple(int(x) for x in col), -1, cv2.LINE_AA)
    return img


def labelled_strip(images_bgr: list[np.ndarray], labels: list[str]) -> np.ndarray:
    """Images side by side (resized to the first one's height), each with a label."""
    import cv2

    h = images_bgr[0].shape[0]
    tiles = []
    for im, label in zip(images_bgr, labels):
        im = cv2.resize(im, (int(round(im.shape[1] * h / im.shape[0])), h)) if im.shape[0] != h else im.copy()
        cv2.putText(im, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(im, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(im)
    return np.concatenate(tiles, 1)


def write_png(path: str | Path, bgr: np.ndarray) -> Path:
    import cv2

    from .artifacts import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(cv2.imencode(".png", bgr)[1].tobytes())
    return path
