"""The in-memory 3DGS scene: activated Gaussian parameters as numpy arrays.

Stored files (INRIA PLY) hold raw values: opacity logits, log scales and unnormalized wxyz quaternions.
:class:`Gaussians` always holds *activated* values: opacity in [0, 1], linear scales, unit wxyz
quaternions. :func:`activate` and :func:`deactivate` convert between the two.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SH_C0 = 0.28209479177387814  # Y_0^0 = 1 / (2 sqrt(pi))
# degrees 1-3 of the real SH basis, in the 3DGS order and signs (the rasterizer's kernels and the frame transform)
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)
NUM_SH_BY_DEGREE = {0: 1, 1: 4, 2: 9, 3: 16}


def sh_degree_from_count(num_coeffs: int) -> int:
    """SH degree from the number of coefficients per channel ((deg + 1)^2)."""
    for deg, k in NUM_SH_BY_DEGREE.items():
        if k == num_coeffs:
            return deg
    raise ValueError(f"{num_coeffs} SH coefficients per channel is not (d+1)^2 for d in 0..3")


@dataclass
class Gaussians:
    """N activated Gaussians.

    means_N3:      (N, 3) float32 world positions
    quats_N4:      (N, 4) float32 unit quaternions, w x y z
    scales_N3:     (N, 3) float32 linear standard deviations along the local axes
    opacities_N:   (N,)   float32 in [0, 1]
    sh_NK3:        (N, K, 3) float32 SH coefficients, K = (degree + 1)^2, [:, 0] is the DC term
    normals_N3:    (N, 3) float32 or None (INRIA files carry zeros)
    source_index_N:(N,)   int64 row of each Gaussian in the file it came from
    """

    means_N3: np.ndarray
    quats_N4: np.ndarray
    scales_N3: np.ndarray
    opacities_N: np.ndarray
    sh_NK3: np.ndarray
    normals_N3: np.ndarray | None = None
    source_index_N: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        n = len(self.means_N3)
        shapes = {
            "means": (self.means_N3.shape, (n, 3)),
            "quats": (self.quats_N4.shape, (n, 4)),
            "scales": (self.scales_N3.shape, (n, 3)),
            "opacities": (self.opacities_N.shape, (n,)),
        }
        for name, (got, want) in shapes.items():
            if tuple(got) != want:
                raise ValueError(f"Gaussians.{name} has shape {got}, expected {want}")
        if self.sh_NK3.ndim != 3 or self.sh_NK3.shape[0] != n or self.sh_NK3.shape[2] != 3:
            raise ValueError(f"Gaussians.sh has shape {self.sh_NK3.shape}, expected ({n}, K, 3)")
        sh_degree_from_count(self.sh_NK3.shape[1])
        if self.source_index_N is None:
            self.source_index_N = np.arange(n, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.means_N3)

    @property
    def sh_degree(self) -> int:
        return sh_degree_from_count(self.sh_NK3.shape[1])

    @property
    def colors_dc_N3(self) -> np.ndarray:
        """View-independent RGB of the DC term, max(SH_C0 * dc + 0.5, 0)."""
        return np.maximum(SH_C0 * self.sh_NK3[:, 0] + 0.5, 0.0)

    def subset(self, index: np.ndarray) -> "Gaussians":
        """The Gaussians at ``index`` (bool mask or integer rows), keeping their source indices."""
        return Gaussians(
            means_N3=self.means_N3[index],
            quats_N4=self.quats_N4[index],
            scales_N3=self.scales_N3[index],
            opacities_N=self.opacities_N[index],
            sh_NK3=self.sh_NK3[index],
            normals_N3=None if self.normals_N3 is None else self.normals_N3[index],
            source_index_N=self.source_index_N[index],
            notes=list(self.notes),
        )


MAX_LOG_SCALE = 80.0  # exp(+-80) ~ 5.5e34 / 1.8e-35: anything beyond is a broken (infinite or zero) scale
MIN_QUAT_NORM = 1e-12   # a smaller raw quaternion has no direction


def degenerate_raw(log_scales_N3: np.ndarray, quats_raw_N4: np.ndarray) -> np.ndarray:
    """(N,) bool: a log-scale outside [-MAX_LOG_SCALE, MAX_LOG_SCALE] or a (near) zero quaternion."""
    with np.errstate(invalid="ignore", over="ignore"):
        bad_scale = (np.abs(log_scales_N3) > MAX_LOG_SCALE).any(axis=1)
        return bad_scale | (np.linalg.norm(np.asarray(quats_raw_N4, np.float64), axis=1) < MIN_QUAT_NORM)


def sigmoid(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    with np.errstate(over="ignore"):  # exp(-x) = inf for x < -88 gives 0, as it should
        return (1.0 / (1.0 + np.exp(-x))).astype(np.float32)


def logit(p: np.ndarray, eps: float = 1e-7) -> np.ndarray:
    p = np.clip(np.asarray(p, dtype=np.float64), eps, 1.0 - eps)
    return np.log(p / (1.0 - p)).astype(np.float32)


def normalize_quats(q_N4: np.ndarray) -> np.ndarray:
    """Unit quaternions; a zero quaternion becomes the identity (1, 0, 0, 0)."""
    q = np.asarray(q_N4, dtype=np.float32)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    out = np.divide(q, norm, out=np.zeros_like(q), where=norm > 0)
    out[norm[:, 0] == 0] = (1.0, 0.0, 0.0, 0.0)
    return out


def activate(opacity_logit_N, log_scales_N3, quats_raw_N4):
    """Raw PLY values -> (opacity in [0,1], linear scale, unit wxyz quaternion)."""
    with np.errstate(over="ignore"):  # an overflowing log-scale becomes inf: readers drop such rows
        scales = np.exp(np.asarray(log_scales_N3, np.float32))
    return sigmoid(opacity_logit_N), scales, normalize_quats(quats_raw_N4)


def deactivate(opacities_N, scales_N3, quats_N4):
    """Activated values -> raw PLY values (logit, log scale, quaternion as is)."""
    with np.errstate(divide="ignore"):
        log_s = np.log(np.maximum(np.asarray(scales_N3, np.float32), np.float32(1e-30)))
    return logit(opacities_N), log_s.astype(np.float32), np.asarray(quats_N4, np.float32)
