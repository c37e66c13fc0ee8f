"""Query images: reading, and intrinsics from --camera, EXIF, or a documented default field of view."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .errors import InputError

DEFAULT_FOV_DEG = 60.0  # horizontal field of view assumed when neither --camera nor EXIF gives a focal length


def read_rgb(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB; InputError when the file is missing or not an image."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError("no such image file", path)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError("not a readable image (PNG, JPEG, ...)", path)
    return img[:, :, ::-1].copy()


def exif_focal_px(path: str | Path, width: int, height: int) -> float | None:
    """Focal length in pixels from EXIF as COLMAP computes it: FocalLengthIn35mmFilm / 35 * max(W, H),
    else FocalLength (mm) * FocalPlaneXResolution (px per unit). None when the file carries neither."""
    try:
        from PIL import Image
    except ImportError:
        return None
    try:
        with Image.open(path) as im:
            exif = im.getexif()
            sub = exif.get_ifd(0x8769)  # Exif sub-IFD holds the focal tags
    except Exception:  # noqa: BLE001 - an unreadable EXIF block is no EXIF
        return None
    f35 = sub.get(0xA405) or exif.get(0xA405)
    if f35:
        return float(f35) / 35.0 * max(width, height)
    f_mm, xres, unit = sub.get(0x920A), sub.get(0xA20E), sub.get(0xA210, 2)
    if f_mm and xres:
        per_mm = {2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}.get(int(unit))
        if per_mm:
            return float(f_mm) * float(xres) / per_mm
    return None


def single_query_camera(image: str | Path, camera_text: str | None) -> tuple["pycolmap.Camera", str | None]:
    """The camera of one query image, and a warning saying where its intrinsics came from (None if given)."""
    from .geometry import make_camera, parse_camera

    rgb = read_rgb(image)
    h, w = rgb.shape[:2]
    if camera_text:
        cam = parse_camera(camera_text)
        if (cam.width, cam.height) != (w, h):
            raise InputError(f"image is {w}x{h} but --camera says {cam.width}x{cam.height}", image)
        return cam, None
    f = exif_focal_px(image, w, h)
    if f:
        return make_camera("SIMPLE_PINHOLE", w, h, [f, w / 2, h / 2]), (
            f"no --camera: focal length {f:.1f} px from EXIF, principal point at the image centre")
    f = 0.5 * w / math.tan(math.radians(DEFAULT_FOV_DEG) / 2)
    return make_camera("SIMPLE_PINHOLE", w, h, [f, w / 2, h / 2]), (
        f"no --camera and no EXIF focal length: assuming a {DEFAULT_FOV_DEG:.0f} degree horizontal field of view "
        f"(f = {f:.1f} px); poses will be off if that is wrong")
