"""ScanNet++ DSLR (https://kaldir.vc.in.tum.de/scannetpp/), one scene as downloaded.

``{scene}/dslr/nerfstudio/transforms.json``: nerfstudio camera-to-world matrices (OpenGL axes) with one
OPENCV_FISHEYE camera (``fl_x fl_y cx cy w h k1 k2 k3 k4``) for ``resized_images/``; training views under
``frames`` and test views under ``test_frames``; frames marked ``is_bad`` are left out. When
``dslr/train_test_lists.json`` is present its ``train``/``test`` lists decide the split.

Undistortion (default) follows the ScanNet++ toolkit: ``cv2.fisheye.estimateNewCameraMatrixForUndistortRectify``
with balance 0, the principal point then moved to the image centre, the images remapped bilinearly; the views
get that PINHOLE camera, which every stage (rendering included) models exactly. Without undistortion the
views keep the OPENCV_FISHEYE camera: PnP uses it exactly, but rendering (refine, training depth) uses only its
pinhole part, which is wrong away from the centre for this lens.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .views import View
from ..errors import InputError
from .layout import Adapted


def _undistorter(cam):
    """-> (PINHOLE camera, function(src image path, dst path)) for an OPENCV_FISHEYE camera."""
    import cv2

    from ..geometry import make_camera

    fx, fy, cx, cy, *k = (float(p) for p in cam.params)
    w, h = cam.width, cam.height
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    D = np.array(k, np.float64)
    new_K = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(K, D, (w, h), np.eye(3), balance=0.0)
    new_K[0, 2], new_K[1, 2] = w / 2.0, h / 2.0
    map1, map2 = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), new_K, (w, h), cv2.CV_32FC1)
    pin = make_camera("PINHOLE", w, h, [new_K[0, 0], new_K[1, 1], new_K[0, 2], new_K[1, 2]])

    def write(src: Path, dst: Path) -> None:
        img = cv2.imread(str(src), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError("not a readable image", src)
        if img.shape[:2] != (h, w):
            raise InputError(f"image is {img.shape[1]}x{img.shape[0]} but transforms.json says {w}x{h}", src)
        und = cv2.remap(img, map1, map2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        if not cv2.imwrite(str(dst), und, [cv2.IMWRITE_JPEG_QUALITY, 95]):
            raise InputError("cannot write the undistorted image", dst)

    return pin, write


def read_scannetpp(scene_dir: str | Path, undistort: bool = True, image_folder: str = "resized_images") -> Adapted:
    from ..geometry.nerfstudio import read_transforms

    scene_dir = Path(scene_dir)
    dslr = scene_dir / "dslr" if (scene_dir / "dslr").is_dir() else scene_dir
    tf = dslr / "nerfstudio" / "transforms.json"
    if not tf.is_file():
        raise InputError("no dslr/nerfstudio/transforms.json: not a ScanNet++ scene folder", scene_dir)
    frames = read_transforms(tf, "frames", skip_bad=True) | read_transforms(tf, "test_frames", skip_bad=True)
    lists = dslr / "train_test_lists.json"
    if lists.is_file():
        try:
            d = json.loads(lists.read_text())
            train_names, test_names = list(d["train"]), list(d["test"])
        except (ValueError, KeyError) as e:
            raise InputError(f"expected {{'train': [...], 'test': [...]}} ({e})", lists) from None
    else:
        train_names = list(read_transforms(tf, "frames", skip_bad=True))
        test_names = list(read_transforms(tf, "test_frames", skip_bad=True))
    images = dslr / image_folder
    adapted = Adapted("scannetpp", scene_dir.name, [], [], notes=[])
    writers: dict[str, tuple] = {}
    for names, dst in ((train_names, adapted.train), (test_names, adapted.test)):
        for n in names:
            if n not in frames:
                continue  # bad frames, or listed but without a pose
            M, cam = frames[n]
            view = View(n, images / n, cam, M)
            if undistort and cam.model.name == "OPENCV_FISHEYE":
                key = tuple(cam.params) + (cam.width, cam.height)
                if key not in writers:
                    writers[key] = _undistorter(cam)
                pin, write = writers[key]
                view.camera = pin
                adapted.image_writers[n] = (lambda dst_path, src=view.image_path, w=write: w(src, dst_path))
                if not view.image_path.is_file():
                    raise InputError("image listed in transforms.json is missing", view.image_path)
            dst.append(view)
    adapted.notes.append("fisheye images undistorted to PINHOLE as the ScanNet++ toolkit does" if writers else
                         "cameras kept as given (OPENCV_FISHEYE: rendering uses its pinhole part)")
    return adapted
