"""Calibration sanity checks shared by the readers, the datasets and ``hybridocc check-data``.

Every check raises :class:`FormatError` (a ValueError) with one line naming the field and what was
expected; callers prefix the file name. The tolerances are loose enough for values printed with six
significant digits (KITTI calib.txt) and tight enough to catch reflections, scaled rotations, K in the
wrong units and placeholder images.
"""

from __future__ import annotations

import numpy as np

from hybridocc.data.formats._io import FormatError

ROTATION_TOL = 1e-3
"""Max |R^T R - I| (element-wise) and |det R - 1| of a rotation matrix."""
FOCAL_RANGE = (0.1, 5.0)
"""fx and fy must lie in this range times max(image H, W): outside it the field of view is beyond 158°
or below 11°, i.e. K is in the wrong units or belongs to another image size."""


def check_rotation(r: np.ndarray, name: str) -> np.ndarray:
    """r (3, 3) must be a proper rotation: |R^T R - I| < 1e-3 element-wise and det R = +1 (within 1e-3)."""
    r = np.asarray(r, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise FormatError(f"{name}: expected a finite (3, 3) rotation matrix, got shape {r.shape}")
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    det = float(np.linalg.det(r))
    if err >= ROTATION_TOL or abs(det - 1.0) >= ROTATION_TOL:
        kind = "a reflection" if det < 0 else ("singular" if abs(det) < 1e-6 else "not orthonormal")
        raise FormatError(
            f"{name}: not a rotation matrix ({kind}: max |R^T R - I| = {err:.3g}, det = {det:.6g}; "
            f"expected |R^T R - I| < {ROTATION_TOL:g} and det = +1)"
        )
    return r


def check_rigid(m: np.ndarray, name: str) -> np.ndarray:
    """m (4, 4) must be a rigid transform: rotation block (see :func:`check_rotation`), last row (0, 0, 0, 1)."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (4, 4):
        raise FormatError(f"{name}: expected a (4, 4) matrix, got shape {m.shape}")
    if np.abs(m[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-6:
        raise FormatError(f"{name}: last row is {m[3].tolist()}, expected [0, 0, 0, 1] (a rigid transform)")
    check_rotation(m[:3, :3], f"{name} rotation")
    return m


def check_intrinsics(k: np.ndarray, name: str, image_hw: tuple[int, int] | None = None) -> np.ndarray:
    """k (3, 3) must be a pinhole K: finite, fx > 0, fy > 0, last row (0, 0, 1).

    With ``image_hw`` = (H, W) of the image it belongs to, also: the principal point lies inside the
    image and fx, fy lie within :data:`FOCAL_RANGE` times max(H, W).
    """
    k = np.asarray(k, dtype=np.float64)
    if k.shape != (3, 3) or not np.all(np.isfinite(k)):
        raise FormatError(f"{name}: expected a finite (3, 3) intrinsic matrix, got shape {k.shape}")
    if not np.any(k):
        raise FormatError(f"{name}: intrinsic matrix K is all zeros")
    fx, fy, cx, cy = float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
    if fx <= 0 or fy <= 0:
        raise FormatError(f"{name}: focal lengths must be positive, got fx = {fx:g}, fy = {fy:g}")
    if np.abs(k[2] - np.array([0.0, 0.0, 1.0])).max() > 1e-6 or k[1, 0] != 0:
        raise FormatError(f"{name}: expected K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {k.tolist()}")
    if image_hw is not None:
        h, w = (int(v) for v in image_hw)
        if not (0.0 <= cx <= w and 0.0 <= cy <= h):
            raise FormatError(
                f"{name}: principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the {w}x{h} (W x H) image "
                "(K belongs to another image size, or the image is a placeholder)"
            )
        size = max(h, w)
        lo, hi = FOCAL_RANGE
        for label, f in (("fx", fx), ("fy", fy)):
            if not lo * size <= f <= hi * size:
                raise FormatError(
                    f"{name}: {label} = {f:g} is {f / size:.3g} x the image size {w}x{h} (W x H); expected "
                    f"{lo:g}..{hi:g} x max(H, W) (K in the wrong units or for another image size?)"
                )
    return k
