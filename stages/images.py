"""Query images: reading, and intrinsics from --camera, EXIF, or a documented default field of view."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .errors import InputError

DEFAULT_FOV_DEG = 60.0  # horizontal field of view assumed when neither --camera nor EXIF gives a focal length


DEFAULT_MAX_PIXELS = 100_000_000  # decoding more pixels than this is refused (a corrupt or hostile header)
ORIENTATION_TAG = 0x0112


def read_rgb(path: str | Path, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """(H, W, 3) uint8 RGB of the pixels as stored; InputError for a missing, corrupt or oversized file.

    Decoded by Pillow, which (unlike OpenCV) fails on a truncated JPEG instead of filling it with grey.
    Grayscale and palette images become RGB, alpha is dropped, 16-bit samples keep their high byte. The EXIF
    orientation is not applied: camera sizes and intrinsics refer to the stored pixels, as in COLMAP.
    ``max_pixels`` (0: no limit) is checked from the header, before anything is decoded.
    """
    import warnings

    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise InputError("no such image file", path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # our own limit applies
            im = Image.open(path)
    except Image.DecompressionBombError as e:
        raise InputError(f"image too large to decode safely ({e})", path) from None
    except (OSError, ValueError, SyntaxError):
        raise InputError("not a readable image (PNG, JPEG, ...)", path) from None
    with im:
        w, h = im.size
        if max_pixels and w * h > max_pixels:
            raise InputError(f"image is {w}x{h} = {w * h:,} pixels, more than the limit of {max_pixels:,} "
                             "(raise it with --max-image-pixels, 0 for none)", path)
        try:
            im.load()
        except (OSError, ValueError, SyntaxError) as e:
            raise InputError(f"corrupt or truncated image ({e})", path) from None
        return _to_rgb8(im, path)


def _to_rgb8(im, path: Path) -> np.ndarray:
    """A loaded Pillow image -> (H, W, 3) uint8."""
    if im.mode in ("I;16", "I;16L", "I;16B", "I;16N"):
        gray = (np.asarray(im, np.uint16) >> 8).astype(np.uint8)  # Pillow's convert() would clip at 255
        return np.repeat(gray[:, :, None], 3, axis=2)
    if im.mode in ("I", "F"):
        raise InputError(f"unsupported pixel format {im.mode!r} (32-bit samples); save it as 8- or 16-bit", path)
    return np.ascontiguousarray(np.asarray(im.convert("RGB"), np.uint8))


def exif_orientation(path: str | Path) -> int:
    """The EXIF orientation tag (1 = as stored, 5-8 = rotated by 90 degrees); 1 when there is none."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            return int(im.getexif().get(ORIENTATION_TAG, 1))
    except Exception:  # noqa: BLE001 - no readable EXIF is no rotation
        return 1


def check_size(path: str | Path, width: int, height: int, camera, what: str = "its camera") -> None:
    """The image must have its camera's size; a hint when an EXIF rotation explains the difference."""
    if (width, height) == (camera.width, camera.height):
        return
    hint = ""
    if (height, width) == (camera.width, camera.height) and exif_orientation(path) in (5, 6, 7, 8):
        hint = ("; the file has an EXIF rotation of 90 degrees, which gsvisloc does not apply (sizes and "
                "intrinsics refer to the stored pixels, as in COLMAP): give the camera of the stored image")
    raise InputError(f"image is {width}x{height} but {what} says {camera.width}x{camera.height}{hint}", path)


def read_query(path: str | Path, camera, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """:func:`read_rgb` of a query image, checked to have its camera's size."""
    rgb = read_rgb(path, max_pixels)
    check_size(path, rgb.shape[1], rgb.shape[0], camera)
    return rgb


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


def single_query_camera(image: str | Path, camera_text: str | None, max_pixels: int = DEFAULT_MAX_PIXELS,
                        ) -> tuple["pycolmap.Camera", str | None]:
    """The camera of one query image, and a warning saying where its intrinsics came from (None if given)."""
    from .geometry import make_camera, parse_camera

    rgb = read_rgb(image, max_pixels)
    h, w = rgb.shape[:2]
    if camera_text:
        cam = parse_camera(camera_text)
        check_size(image, w, h, cam, "--camera")
        return cam, None
    f = exif_focal_px(image, w, h)
    if f:
        return make_camera("SIMPLE_PINHOLE", w, h, [f, w / 2, h / 2]), (
            f"no --camera: focal length {f:.1f} px from EXIF, principal point at the image centre")
    f = 0.5 * w / math.tan(math.radians(DEFAULT_FOV_DEG) / 2)
    return make_camera("SIMPLE_PINHOLE", w, h, [f, w / 2, h / 2]), (
        f"no --camera and no EXIF focal length: assuming a {DEFAULT_FOV_DEG:.0f} degree horizontal field of view "
        f"(f = {f:.1f} px); poses will be off if that is wrong")
