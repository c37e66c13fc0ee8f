"""Render a 3DGS scene from a COLMAP camera and a cam_from_world pose.

:func:`render` follows the INRIA rasterizer (EWA splatting with the 0.3 px low-pass, 3-sigma tile
extent, alpha = min(0.99, o exp(power)), skip alpha < 1/255, stop before the transmittance drops below
1e-4, colour max(SH + 0.5, 0)) with DESIGN.md's conventions: near plane 0.01, pixel (i, j) sampled at
(i + 0.5, j + 0.5), u = fx X / Z + cx. Backends: ``cpu`` (numba, :mod:`.cpu`) and ``gsplat`` (CUDA);
``auto`` takes gsplat only when CUDA and gsplat are both there. :mod:`.reference` is a plain, slow
numpy version of the same semantics that the tests compare the fast paths with.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError

BACKENDS = ("auto", "cpu", "gsplat")
SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


@dataclass
class RenderOutput:
    """One rendered view (H, W from the camera).

    rgb_HW3:      float32 in [0, 1] (background composited; values may exceed 1 where SH do)
    alpha_HW:     float32, 1 - final transmittance
    depth_HW:     float32 expected camera-z depth sum(w z) / sum(w); 0 where alpha == 0
    depth_acc_HW: float32 accumulated depth sum(w z)
    notes:        what was approximated (distortion ignored, backend used, ...)
    """

    rgb_HW3: np.ndarray
    alpha_HW: np.ndarray
    depth_HW: np.ndarray
    depth_acc_HW: np.ndarray
    notes: list[str] = field(default_factory=list)


def pose_matrix(cam_from_world) -> tuple[np.ndarray, np.ndarray]:
    """pycolmap.Rigid3d or a (3, 4)/(4, 4) [R | t] matrix -> (R (3, 3), t (3,)) float64."""
    M = cam_from_world.matrix() if hasattr(cam_from_world, "matrix") else cam_from_world
    M = np.asarray(M, np.float64)
    if M.shape not in ((3, 4), (4, 4)) or not np.all(np.isfinite(M[:3])):
        raise InputError(f"cam_from_world must be a Rigid3d or a finite (3, 4)/(4, 4) matrix, got shape {M.shape}")
    R = M[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise InputError("cam_from_world rotation is not a rotation matrix")
    return R, M[:3, 3].copy()


def camera_intrinsics(camera) -> tuple[np.ndarray, int, int, list[str]]:
    """(K (3, 3), width, height, notes) of the pinhole part of a pycolmap camera."""
    from ..geometry import pinhole_intrinsics

    K, notes = pinhole_intrinsics(camera)
    if camera.model.name not in SUPPORTED_MODELS and not notes:
        notes = [f"camera model {camera.model.name}: rendered with its pinhole part"]
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError(f"camera focal lengths {K[0, 0]}, {K[1, 1]} are not positive")
    return K, int(camera.width), int(camera.height), list(notes)


def _cuda_gsplat() -> bool:
    """gsplat importable and CUDA available (torch is imported only when gsplat is installed)."""
    import importlib.util

    if importlib.util.find_spec("gsplat") is None:
        return False
    try:
        import torch

        if not torch.cuda.is_available():
            return False
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return True


def render(g, camera, cam_from_world, background=(0.0, 0.0, 0.0), backend: str = "auto") -> RenderOutput:
    """Render Gaussians ``g`` (activated :class:`~stages.gaussians.Gaussians`) seen by ``camera``
    (pycolmap.Camera; distortion is ignored with a note) at ``cam_from_world`` (X_cam = R X_world + t)."""
    if backend not in BACKENDS:
        raise InputError(f"unknown render backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    K, width, height, notes = camera_intrinsics(camera)
    R, t = pose_matrix(cam_from_world)
    bg = np.asarray(background, np.float32).reshape(-1)
    if bg.shape != (3,) or not np.all(np.isfinite(bg)):
        raise InputError(f"background must be three finite numbers, got {background!r}")
    if backend == "auto":
        backend = "gsplat" if _cuda_gsplat() else "cpu"
    if backend == "gsplat":
        from .gsplat_backend import render_gsplat

        rgb, alpha, depth_acc = render_gsplat(g, K, R, t, width, height, bg)
        notes.append("rendered with gsplat on CUDA")
    else:
        from .cpu import render_cpu

        rgb, alpha, depth_acc = render_cpu(g, K, R, t, width, height, bg)
    depth = np.divide(depth_acc, alpha, out=np.zeros_like(depth_acc), where=alpha > 0)
    return RenderOutput(rgb_HW3=rgb, alpha_HW=alpha, depth_HW=depth, depth_acc_HW=depth_acc, notes=notes)


def render_depth_at(g, camera, cam_from_world, pixels_M2: np.ndarray, backend: str = "auto") -> np.ndarray:
    """:func:`render`'s ``depth_HW`` at the integer pixels ``pixels_M2`` (x, y, inside the camera's image) only, (M,)
    float32: on the CPU composited at those pixels alone, with the same values to a unit in the last place (a test
    that reads a few pixels of a depth render, like PnP's visibility test, no longer pays for the whole image)."""
    if backend not in BACKENDS:
        raise InputError(f"unknown render backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    pix = np.asarray(pixels_M2, np.int64).reshape(-1, 2)
    if backend == "gsplat" or (backend == "auto" and _cuda_gsplat()):
        return render(g, camera, cam_from_world, backend=backend).depth_HW[pix[:, 1], pix[:, 0]]
    from .cpu import depth_at_cpu

    K, width, height, _ = camera_intrinsics(camera)
    if len(pix) and not ((pix >= 0).all() and (pix[:, 0] < width).all() and (pix[:, 1] < height).all()):
        raise InputError(f"render_depth_at: pixels outside the {width}x{height} image")
    R, t = pose_matrix(cam_from_world)
    alpha, depth_acc = depth_at_cpu(g, K, R, t, width, height, pix)
    return np.divide(depth_acc, alpha, out=np.zeros_like(depth_acc), where=alpha > 0)


__all__ = ["BACKENDS", "RenderOutput", "camera_intrinsics", "pose_matrix", "render", "render_depth_at"]
