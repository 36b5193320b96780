"""SemanticKITTI SSC files (anchors §5): bit-packed voxel masks, uint16 label volumes, calib, poses.

Voxel volumes are 256 x 256 x 32 in the velodyne frame, [x, y, z] order (z fastest). Packed files
store 8 voxels per byte, most significant bit first (bit 7 of byte i = voxel 8i).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hybridocc.data.formats._io import FormatError, atomic_write, require_file
from hybridocc.data.formats.calib import check_intrinsics, check_rotation

SEMANTICKITTI_GRID_SHAPE = (256, 256, 32)
SEMANTICKITTI_NUM_CLASSES = 20
IGNORE_LABEL = 255

LEARNING_MAP: dict[int, int] = {
    0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 7, 32: 8,
    40: 9, 44: 10, 48: 11, 49: 12, 50: 13, 51: 14, 52: 0, 60: 9, 70: 15, 71: 16, 72: 17,
    80: 18, 81: 19, 99: 0, 252: 1, 253: 7, 254: 6, 255: 8, 256: 5, 257: 5, 258: 4, 259: 5,
}
"""Raw SemanticKITTI id -> 20 training classes (semantic-kitti.yaml learning_map)."""

LEARNING_MAP_INV: dict[int, int] = {
    0: 0, 1: 10, 2: 11, 3: 15, 4: 18, 5: 20, 6: 30, 7: 31, 8: 32, 9: 40, 10: 44, 11: 48, 12: 49, 13: 50,
    14: 51, 15: 70, 16: 71, 17: 72, 18: 80, 19: 81,
}
"""20 training classes -> raw SemanticKITTI id (semantic-kitti.yaml learning_map_inv): what ``.label`` files hold."""

CLASS_NAMES = (
    "empty", "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist", "motorcyclist",
    "road", "parking", "sidewalk", "other-ground", "building", "fence", "vegetation", "trunk", "terrain",
    "pole", "traffic-sign",
)


def _completion_lut() -> np.ndarray:
    """uint16 raw id -> uint8 class for completion: raw 0 -> 0, ids that map to 0 (or are unknown) -> 255."""
    lut = np.full(65536, IGNORE_LABEL, dtype=np.uint8)
    for raw, cls in LEARNING_MAP.items():
        lut[raw] = cls if cls != 0 else IGNORE_LABEL
    lut[0] = 0
    return lut


_COMPLETION_LUT = _completion_lut()


def map_raw_labels(raw: np.ndarray) -> np.ndarray:
    """Raw ids (any shape, integer 0..65535) -> uint8 classes 0..19 / 255 (completion rule)."""
    arr = np.asarray(raw)
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"raw SemanticKITTI labels must be integers, got dtype {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() > 65535):
        raise ValueError(f"raw SemanticKITTI labels must be in 0..65535, got [{int(arr.min())}, {int(arr.max())}]")
    return _COMPLETION_LUT[arr.astype(np.int64)]


def _num_voxels(shape: tuple[int, ...]) -> int:
    n = int(np.prod(shape))
    if n % 8 != 0:
        raise ValueError(f"packed volume shape {tuple(shape)} has {n} voxels, not a multiple of 8")
    return n


def read_packed_bits(path: str | os.PathLike, shape: tuple[int, int, int] = SEMANTICKITTI_GRID_SHAPE) -> np.ndarray:
    """Read a bit-packed voxel mask (.bin / .invalid / .occluded) -> bool (X, Y, Z)."""
    n = _num_voxels(shape)
    p = require_file(path, "packed voxel file")
    size = p.stat().st_size
    if size != n // 8:
        raise FormatError(f"{p}: packed voxel file has {size} B, expected {n // 8} B for shape {tuple(shape)}")
    bits = np.unpackbits(np.fromfile(p, dtype=np.uint8), bitorder="big")
    return bits.reshape(shape).astype(bool)


def write_packed_bits(path: str | os.PathLike, volume: np.ndarray) -> Path:
    """Write a bool/0-1 volume (X, Y, Z) as MSB-first packed bits (atomic)."""
    vol = np.asarray(volume)
    _num_voxels(vol.shape)
    if vol.dtype != bool:
        if not np.issubdtype(vol.dtype, np.integer) or (vol.size and (vol.min() < 0 or vol.max() > 1)):
            raise ValueError(f"{path}: packed volume must be bool or 0/1 integers, got dtype {vol.dtype}")
    packed = np.packbits(vol.astype(bool).reshape(-1), bitorder="big")
    return atomic_write(path, lambda fh: fh.write(packed.tobytes()))


def read_label_volume(
    path: str | os.PathLike,
    invalid: np.ndarray | str | os.PathLike | None = None,
    shape: tuple[int, int, int] = SEMANTICKITTI_GRID_SHAPE,
) -> np.ndarray:
    """Read an SSC ``.label`` (uint16 raw ids, one per voxel) -> uint8 (X, Y, Z) classes 0..19, 255 ignore.

    raw 0 -> 0 (empty); every other id that maps to 0 (outlier, other-structure, other-object) or is
    unknown -> 255; voxels where ``invalid`` (bool volume or path to a packed ``.invalid``) is set -> 255.
    """
    n = int(np.prod(shape))
    p = require_file(path, "SemanticKITTI label volume")
    size = p.stat().st_size
    if size != 2 * n:
        raise FormatError(
            f"{p}: label volume has {size} B, expected {2 * n} B (uint16 x {n} voxels for shape {tuple(shape)})"
        )
    labels = map_raw_labels(np.fromfile(p, dtype="<u2")).reshape(shape)
    if invalid is not None:
        if isinstance(invalid, (str, os.PathLike)):
            inv = read_packed_bits(invalid, shape)
        else:
            inv = np.asarray(invalid)
            if inv.shape != tuple(shape):
                raise ValueError(f"{p}: invalid mask has shape {inv.shape}, expected {tuple(shape)}")
            inv = inv.astype(bool)
        labels[inv] = IGNORE_LABEL
    return labels


def write_label_volume(path: str | os.PathLike, classes: np.ndarray) -> Path:
    """Write class labels (X, Y, Z) 0..19 as an SSC ``.label`` file: uint16 raw ids (``LEARNING_MAP_INV``), one
    per voxel in C order, the layout of the SemanticKITTI SSC ground truth and benchmark predictions (atomic).

    :func:`read_label_volume` reads the file back to the same classes. Label 255 (ignore) has no raw id
    and is refused, as is any value outside 0..19.
    """
    vol = np.asarray(classes)
    if vol.ndim != 3:
        raise ValueError(f"{path}: SemanticKITTI labels must be (X, Y, Z), got shape {vol.shape}")
    if vol.dtype == bool or not np.issubdtype(vol.dtype, np.integer):
        raise ValueError(f"{path}: SemanticKITTI labels must be integers, got dtype {vol.dtype}")
    bad = (vol < 0) | (vol >= SEMANTICKITTI_NUM_CLASSES)
    if bad.any():
        at = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{path}: label {int(vol[at])} at {list(at)} is not a SemanticKITTI class "
                         f"(expected 0..{SEMANTICKITTI_NUM_CLASSES - 1})")
    lut = np.array([LEARNING_MAP_INV[c] for c in range(SEMANTICKITTI_NUM_CLASSES)], dtype="<u2")
    raw = lut[vol.astype(np.int64)]
    return atomic_write(path, lambda fh: fh.write(np.ascontiguousarray(raw).tobytes()))


# ------------------------------------------------------------------------------ calib / poses
class MissingCalibrationError(KeyError, FormatError):
    """A calibration entry was asked for but the file does not have it."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class KittiCalib(dict):
    """dict[str, ndarray] of calibration matrices; a missing key raises MissingCalibrationError naming the file."""

    def __init__(self, entries: dict[str, np.ndarray], source: str) -> None:
        super().__init__(entries)
        self.source = source

    def __missing__(self, key: str) -> np.ndarray:
        hint = " (velodyne->cam0; the odometry calib.txt of SemanticKITTI has it)" if key == "Tr" else ""
        raise MissingCalibrationError(f"{self.source}: calibration has no '{key}' entry{hint}; found {sorted(self)}")


_CALIB_SHAPES = {12: (3, 4), 9: (3, 3)}
_REQUIRED_CALIB = ("P0", "P1", "P2", "P3")


def read_calib(path: str | os.PathLike) -> KittiCalib:
    """Read a KITTI ``calib.txt`` (``KEY: v1 v2 ...`` lines) -> {P0..P3: (3, 4), Tr: (3, 4) if present, ...}.

    12 values -> (3, 4), 9 values -> (3, 3). P0..P3 and Tr must have 12 finite values.
    """
    p = require_file(path, "calibration file")
    entries: dict[str, np.ndarray] = {}
    try:
        text = p.read_bytes().decode("utf-8")
    except UnicodeDecodeError as err:
        raise FormatError(f"{p}: not a text calibration file (byte {err.start} is not UTF-8)") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        key = key.strip()
        if not sep or not key:
            raise FormatError(f"{p}: line {lineno} is not 'KEY: values': {line[:60]!r}")
        try:
            values = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise FormatError(f"{p}: '{key}' (line {lineno}) has non-numeric values") from None
        if key in _REQUIRED_CALIB + ("Tr",) and values.size != 12:
            raise FormatError(f"{p}: '{key}' has {values.size} values, expected 12 (a 3x4 matrix)")
        if values.size not in _CALIB_SHAPES:
            raise FormatError(f"{p}: '{key}' has {values.size} values, expected 12 (3x4) or 9 (3x3)")
        if not np.all(np.isfinite(values)):
            raise FormatError(f"{p}: '{key}' contains non-finite values")
        entries[key] = values.reshape(_CALIB_SHAPES[values.size])
    missing = [k for k in _REQUIRED_CALIB if k not in entries]
    if missing:
        raise FormatError(f"{p}: calibration lacks {missing}; found {sorted(entries)}")
    return KittiCalib(entries, str(p))


def _calib_matrix(calib: dict, key: str) -> np.ndarray:
    m = np.asarray(calib[key], dtype=np.float64)
    if m.shape != (3, 4):
        raise FormatError(f"{getattr(calib, 'source', 'calib')}: '{key}' has shape {m.shape}, expected (3, 4)")
    if not np.all(np.isfinite(m)):
        raise FormatError(f"{getattr(calib, 'source', 'calib')}: '{key}' contains non-finite values")
    return m


def cam2_intrinsics(calib: dict) -> np.ndarray:
    """Left colour camera intrinsics K = P2[:3, :3] (3, 3) (fx, fy > 0, last row 0 0 1, else FormatError)."""
    src = getattr(calib, "source", "calib")
    return check_intrinsics(_calib_matrix(calib, "P2")[:, :3].copy(), f"{src}: 'P2' intrinsics")


def velo2cam2_matrix(calib: dict) -> np.ndarray:
    """velodyne -> cam2 (4, 4) = T_cam0->cam2 · Tr, T_cam0->cam2 a pure x-shift of P2[0,3] / P2[0,0].

    SceneRF's convention: only the x baseline (~0.06 m) of P2 is kept (P2[1,3], P2[2,3] are a few mm
    and dropped). MonoScene uses Tr alone (cam0 frame). Raises MissingCalibrationError without Tr.
    """
    tr = np.eye(4)
    tr[:3, :] = _calib_matrix(calib, "Tr")
    check_rotation(tr[:3, :3], f"{getattr(calib, 'source', 'calib')}: 'Tr' rotation")
    p2 = _calib_matrix(calib, "P2")
    if p2[0, 0] == 0:
        raise FormatError(f"{getattr(calib, 'source', 'calib')}: P2[0, 0] (fx) is zero")
    shift = np.eye(4)
    shift[0, 3] = p2[0, 3] / p2[0, 0]
    return shift @ tr


def read_poses(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI ``poses.txt`` (12 values per line, row-major 3x4 cam0 poses) -> (F, 4, 4) float64."""
    p = require_file(path, "poses file")
    try:
        values = np.loadtxt(p, dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise FormatError(f"{p}: poses file is not numeric rows ({err})") from None
    if values.size == 0 or values.shape[1] != 12:
        raise FormatError(f"{p}: expected 12 values per line (3x4 pose), got shape {values.shape}")
    if not np.all(np.isfinite(values)):
        raise FormatError(f"{p}: poses contain non-finite values")
    poses = np.tile(np.eye(4), (values.shape[0], 1, 1))
    poses[:, :3, :] = values.reshape(-1, 3, 4)
    return poses
