"""Cambridge Landmarks (https://www.repository.cam.ac.uk/handle/1810/251342), in the two forms users have.

hloc form (:func:`read_cambridge_hloc`): the scene's images as downloaded (``seqN/frameNNNNN.png``,
1920x1080) and hloc's COLMAP models (``CambridgeLandmarks_Colmap_Retriangulated_1024px/{scene}``:
``empty_all`` with every image, ``model_train`` triangulated from the training images, ``list_query.txt``
naming the test images). Those models' SIMPLE_RADIAL cameras are at 1024 px; like hloc, the focal length
and principal point are rescaled to each image file's size (the aspect must not change).

Original form (:func:`read_cambridge_original`): ``dataset_train.txt`` / ``dataset_test.txt`` (three header
lines, then ``name X Y Z W P Q R``: the camera centre in the world and the world-to-camera rotation as a
wxyz quaternion, as VisualSfM writes them) and ``reconstruction.nvm`` for the focal lengths (``name f qw qx
qy qz cx cy cz r 0`` per camera; names end in .jpg where the files are .png). The NVM's radial term is a
different model from COLMAP's and is left out (SIMPLE_PINHOLE, principal point at the centre), so prefer the
hloc form when you have it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .views import View
from ..errors import InputError
from .layout import Adapted, image_size


def _rescaled(cam, path: Path):
    from ..geometry import scaled_camera

    w, h = image_size(path)
    if (w, h) == (cam.width, cam.height):
        return cam
    if abs(w / cam.width - h / cam.height) > 1e-3 * max(w / cam.width, 1.0) + 1.0 / cam.height:
        raise InputError(f"image is {w}x{h} but its camera is {cam.width}x{cam.height}: not a uniform rescale", path)
    return scaled_camera(cam, w, h)


def _model(path: Path):
    import pycolmap

    if not path.is_dir():
        raise InputError("COLMAP model folder missing", path)
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as e:  # noqa: BLE001
        raise InputError(f"not a readable COLMAP model ({e})", path) from None


def _names(path: Path) -> list[str]:
    if not path.is_file():
        raise InputError("query list missing", path)
    return [s.split()[0] for s in path.read_text().splitlines() if s.strip()]


def read_cambridge_hloc(images_root: str | Path, gt_dir: str | Path) -> Adapted:
    """Views from hloc's Cambridge models; points3D of ``model_train`` become the initial point cloud."""
    images_root, gt_dir = Path(images_root), Path(gt_dir)
    all_rec = _model(gt_dir / "empty_all")
    queries = set(_names(gt_dir / "list_query.txt"))
    by_name = {im.name: im for im in all_rec.images.values()}
    missing = sorted(queries - set(by_name))
    if missing:
        raise InputError(f"{len(missing)} query images (first {missing[0]!r}) are not in empty_all", gt_dir)
    train_rec = _model(gt_dir / "model_train") if (gt_dir / "model_train").is_dir() else None
    train_names = sorted({im.name for im in train_rec.images.values()} if train_rec else set(by_name) - queries)
    cams: dict[tuple[int, str], object] = {}

    def view(name: str) -> View:
        im = by_name[name]
        path = images_root / name
        key = (im.camera_id, str(image_size(path)))
        if key not in cams:
            cams[key] = _rescaled(all_rec.cameras[im.camera_id], path)
        return View(name, path, cams[key], np.asarray(im.cam_from_world().matrix(), np.float64))

    train = [view(n) for n in train_names if n in by_name]
    test = [view(n) for n in sorted(queries)]
    pts = cols = None
    notes = [f"cameras rescaled from the models' size to the image files' size ({len(cams)} camera(s))"]
    if train_rec is not None and train_rec.num_points3D():
        p3 = list(train_rec.points3D.values())
        pts = np.array([p.xyz for p in p3], np.float64)
        cols = np.array([p.color for p in p3], np.uint8)
        notes.append(f"sparse/0/points3D: {len(pts)} points of model_train")
    return Adapted("cambridge", gt_dir.name, train, test, pts, cols, notes)


def _read_poses_txt(path: Path) -> dict[str, np.ndarray]:
    from ..geometry import rotmat_from_wxyz

    if not path.is_file():
        raise InputError("missing (expected the dataset's own split file)", path)
    out = {}
    for num, line in enumerate(path.read_text().splitlines(), 1):
        w = line.split()
        if len(w) != 8:
            continue  # the three header lines
        try:
            v = np.array([float(x) for x in w[1:]])
        except ValueError:
            if num <= 3:
                continue
            raise InputError(f"line {num}: expected 'name X Y Z W P Q R'", path) from None
        if not np.all(np.isfinite(v)) or np.linalg.norm(v[3:]) < 1e-12:
            raise InputError(f"line {num}: not a finite pose with a unit quaternion", path)
        R = rotmat_from_wxyz(v[3:] / np.linalg.norm(v[3:]))
        out[w[0]] = np.concatenate([R, (-R @ v[:3])[:, None]], 1)  # t = -R C
    return out


def _read_nvm_focals(path: Path) -> dict[str, float]:
    if not path.is_file():
        raise InputError("missing (its focal lengths are the intrinsics)", path)
    lines = [s for s in path.read_text().splitlines()]
    k = 1
    while k < len(lines) and not lines[k].strip():
        k += 1
    try:
        n = int(lines[k].split()[0])
        out = {}
        for line in lines[k + 1:k + 1 + n]:
            w = line.split()
            out[w[0].rsplit(".", 1)[0]] = float(w[1])
    except (IndexError, ValueError):
        raise InputError("not an NVM_V3 file (camera count and 'name focal ...' lines)", path) from None
    return out


def read_cambridge_original(root: str | Path) -> Adapted:
    """Views from ``dataset_{train,test}.txt`` + ``reconstruction.nvm`` (see the module docstring)."""
    from ..geometry import make_camera

    root = Path(root)
    focals = _read_nvm_focals(root / "reconstruction.nvm")
    splits = {}
    skipped = 0
    for split in ("train", "test"):
        views = []
        for name, M in _read_poses_txt(root / f"dataset_{split}.txt").items():
            f = focals.get(name.rsplit(".", 1)[0])
            path = root / name
            if f is None or not path.is_file():
                skipped += 1  # images left out of the reconstruction, as DSAC* and ACE skip them
                continue
            w, h = image_size(path)
            views.append(View(name, path, make_camera("SIMPLE_PINHOLE", w, h, [f, w / 2, h / 2]), M))
        splits[split] = views
    notes = ["intrinsics: NVM focal, principal point at the image centre, NVM radial term ignored"]
    if skipped:
        notes.append(f"{skipped} listed images skipped (not in reconstruction.nvm or not on disk)")
    return Adapted("cambridge", root.name, splits["train"], splits["test"], notes=notes)
