"""The training output of INRIA 3DGS (graphdeco-inria/gaussian-splatting), read as its ``train.py`` leaves it.

``OUT/`` (the ``--model_path``) holds:

- ``point_cloud/iteration_N/point_cloud.ply``: the model at each saved iteration; the highest N (as a number)
  is used, and a highest folder without its PLY (an interrupted save) is an error rather than a silent fallback;
- ``cameras.json``: one entry per camera with ``img_name`` (the image's name without extension), ``width``,
  ``height``, ``position`` (the camera centre), ``rotation`` (the camera-to-world rotation, as rows), ``fx``, ``fy``
  (pixels; the principal point is the image centre, as INRIA's rasterizer assumes);
- ``cfg_args``: ``str(Namespace(...))`` of the training arguments, which names ``source_path`` (the COLMAP
  folder it trained on, absolute) and ``images`` (its image folder under it). It is parsed as literals, never
  evaluated.

Where ``source_path/sparse/0`` exists its cameras (with their distortion) are used instead of the pinhole that
cameras.json can express, after checking that both agree on every pose (so a renamed or re-ordered image is
caught). Cameras are scaled to the image files' size when that differs (``images_2`` and the like). The split is
INRIA's ``--eval`` one: every 8th view by sorted name is held out.
"""
from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np

from .views import View
from ..errors import InputError
from .layout import Adapted, image_size

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".JPG", ".JPEG", ".PNG", ".tif", ".tiff", ".bmp", ".webp")


def parse_cfg_args(path: str | Path) -> dict:
    """The keyword arguments of a ``Namespace(key=literal, ...)`` line (INRIA's ``cfg_args``), without eval."""
    path = Path(path)
    try:
        text = path.read_text().strip()
    except OSError as e:
        raise InputError(f"cannot read ({e.strerror})", path) from None
    why = "is not the Namespace(...) line that INRIA's train.py writes"
    try:
        node = ast.parse(text, mode="eval").body
    except SyntaxError:
        raise InputError(why, path) from None
    if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "Namespace"
            and not node.args and all(k.arg for k in node.keywords)):
        raise InputError(why, path)
    out = {}
    for k in node.keywords:
        try:
            out[k.arg] = ast.literal_eval(k.value)
        except ValueError:
            raise InputError(f"{why}: {k.arg}= is not a literal", path) from None
    return out


def read_cameras_json(path: str | Path) -> list[dict]:
    """INRIA's cameras.json -> [{name, width, height, cam_from_world (3, 4), fx, fy}], each entry checked."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except OSError as e:
        raise InputError(f"cannot read ({e.strerror})", path) from None
    except ValueError as e:
        raise InputError(f"not JSON ({e})", path) from None
    if not isinstance(doc, list) or not doc:
        raise InputError("cameras.json must be a non-empty list of cameras", path)
    out, seen = [], set()
    for i, c in enumerate(doc):
        where = f"camera {i}"
        if not isinstance(c, dict):
            raise InputError(f"{where} is not an object", path)
        missing = [k for k in ("img_name", "width", "height", "position", "rotation", "fx", "fy") if k not in c]
        if missing:
            raise InputError(f"{where} ({c.get('img_name', '?')}): missing {', '.join(missing)}", path)
        try:
            C = np.asarray(c["position"], np.float64)
            R = np.asarray(c["rotation"], np.float64)
            w, h, fx, fy = int(c["width"]), int(c["height"]), float(c["fx"]), float(c["fy"])
        except (TypeError, ValueError):
            raise InputError(f"{where} ({c['img_name']}): a field is not a number or a list of numbers", path) from None
        if C.shape != (3,) or R.shape != (3, 3) or not (np.isfinite(C).all() and np.isfinite(R).all()):
            raise InputError(f"{where} ({c['img_name']}): position must be 3 finite numbers and rotation 3 x 3", path)
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
            raise InputError(f"{where} ({c['img_name']}): rotation is not a rotation matrix (R R^T != I or det < 0)",
                             path)
        if w <= 0 or h <= 0 or not (np.isfinite(fx) and np.isfinite(fy) and fx > 0 and fy > 0):
            raise InputError(f"{where} ({c['img_name']}): width, height, fx and fy must be positive", path)
        name = str(c["img_name"])
        if name in seen:
            raise InputError(f"{where}: image {name!r} listed twice", path)
        seen.add(name)
        M = np.zeros((3, 4))
        M[:, :3] = R.T               # world -> camera rotation
        M[:, 3] = -R.T @ C
        out.append(dict(name=name, width=w, height=h, cam_from_world=M, fx=fx, fy=fy))
    return out


def _image_index(folder: Path) -> dict[str, list[str]]:
    """{name without extension: [names relative to folder]} for the image files under ``folder``; both the
    relative path and the bare file name (INRIA's older ``img_name``) are keys."""
    index: dict[str, list[str]] = {}
    for p in sorted(folder.rglob("*")):
        if p.suffix in IMAGE_SUFFIXES and p.is_file():
            rel = p.relative_to(folder).as_posix()
            for key in {rel.rsplit(".", 1)[0], p.stem}:
                index.setdefault(key, []).append(rel)
    return index


def read_inria(out_dir: str | Path, source: str | Path | None = None, images: str | None = None) -> Adapted:
    """An INRIA output folder as train/test views (see the module docstring). ``source`` / ``images`` replace
    cfg_args' ``source_path`` / ``images`` (a model trained on another machine)."""
    from ..evaluate import pose_errors
    from ..gaussians import resolve_scene_path
    from ..geometry import make_camera, scaled_camera

    out = Path(out_dir)
    if not out.is_dir():
        raise InputError("no such INRIA output folder", out)
    ply = resolve_scene_path(out)
    cams = read_cameras_json(out / "cameras.json")
    cfg = {}
    if (out / "cfg_args").is_file():
        cfg = parse_cfg_args(out / "cfg_args")
    elif source is None:
        raise InputError("no cfg_args (which names the training images): gsvisloc dataset inria OUT --source "
                         "COLMAP_FOLDER -o SCENE_DIR", out)
    if source is None and "source_path" not in cfg:
        raise InputError("cfg_args names no source_path: gsvisloc dataset inria OUT --source COLMAP_FOLDER "
                         "-o SCENE_DIR", out / "cfg_args")
    src = Path(source if source is not None else cfg["source_path"])
    if not src.is_absolute():
        src = (out / src) if source is None else src.resolve()
    folder = src / (images or cfg.get("images") or "images")
    if not folder.is_dir():
        hint = "" if source is not None else (" (cfg_args' source_path; for data elsewhere on this machine: gsvisloc "
                                              "dataset inria OUT --source DIR -o SCENE_DIR, then use SCENE_DIR)")
        raise InputError(f"the training images are not here{hint}", folder)
    index = _image_index(folder)
    notes = [f"3DGS: {ply.relative_to(out)}", f"images: {folder}"]
    colmap = {}
    if (src / "sparse" / "0").is_dir():
        import pycolmap

        try:
            rec = pycolmap.Reconstruction(str(src / "sparse" / "0"))
        except Exception as e:  # noqa: BLE001 - pycolmap raises plain RuntimeError/ValueError
            raise InputError(f"not a readable COLMAP model ({e})", src / "sparse" / "0") from None
        for img in rec.images.values():
            colmap[img.name.rsplit(".", 1)[0]] = (img.name, rec.cameras[img.camera_id],
                                                   np.asarray(img.cam_from_world().matrix(), np.float64))
            colmap.setdefault(Path(img.name).stem, colmap[img.name.rsplit(".", 1)[0]])
        notes.append(f"cameras from {src / 'sparse' / '0'} (checked against cameras.json's poses)")
    else:
        notes.append("cameras from cameras.json: pinhole, principal point at the image centre")
    centres = np.array([-c["cam_from_world"][:, :3].T @ c["cam_from_world"][:, 3] for c in cams])
    extent = float(np.linalg.norm(centres.max(0) - centres.min(0))) or 1.0
    views = []
    for c in cams:
        hits = index.get(c["name"], [])
        if not hits:
            raise InputError(f"cameras.json names image {c['name']!r}, which is not in the image folder "
                             f"(renamed or moved?)", folder)
        if len(hits) > 1:
            raise InputError(f"cameras.json's image {c['name']!r} matches {len(hits)} files ({', '.join(hits[:3])})",
                             folder)
        name = hits[0]
        M = c["cam_from_world"]
        if colmap:
            hit = colmap.get(c["name"])
            if hit is None:
                raise InputError(f"image {c['name']!r} of cameras.json is not in the COLMAP model", src / "sparse" / "0")
            _, cam, M_colmap = hit
            dc, dr = pose_errors(M, M_colmap)
            if dc > 1e-5 * extent or dr > 1e-3:
                raise InputError(f"image {c['name']!r}: cameras.json and sparse/0 disagree on its pose by "
                                 f"{dc:.3g} units / {dr:.3g}° (images renamed, or a different COLMAP model?)", src)
            M = M_colmap
        else:
            cam = make_camera("PINHOLE", c["width"], c["height"], [c["fx"], c["fy"], c["width"] / 2, c["height"] / 2])
        w, h = image_size(folder / name)
        if (w, h) != (cam.width, cam.height):
            if abs(w / h - cam.width / cam.height) > 0.01:
                raise InputError(f"image {name} is {w} x {h} but its camera is {cam.width} x {cam.height} "
                                 f"(another aspect ratio)", folder)
            cam = scaled_camera(cam, w, h)
        views.append(View(name, folder / name, cam, M))
    views.sort(key=lambda v: v.name)
    train = [v for i, v in enumerate(views) if i % 8]
    test = [v for i, v in enumerate(views) if i % 8 == 0]
    notes.append("every 8th view (by name) held out, as INRIA's --eval" + (
        "" if cfg.get("eval", True) else "; cfg_args says eval=False, so the 3DGS saw the held-out views"))
    return Adapted("inria", out.resolve().name, train, test, notes=notes, scene_ply=ply)


def is_inria_output(path: str | Path) -> bool:
    p = Path(path)
    return (p / "cameras.json").is_file() and (p / "point_cloud").is_dir()
