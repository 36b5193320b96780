"""SurroundOcc ground truth: one ``.npy`` per key-frame holding int rows ``[x, y, z, label]``.

Indices are voxel indices of the 200 x 200 x 16 LiDAR-frame grid (anchors §1.11); only non-empty
voxels are stored. Label 0 in the file is "noise" and becomes 255 (ignore) in the dense volume;
voxels without a row are empty (0). Dense volumes are uint8 indexed ``[x, y, z]``.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from hybridocc.data.formats._io import FormatError, atomic_write, require_file

SURROUNDOCC_GRID_SHAPE = (200, 200, 16)
SURROUNDOCC_NUM_CLASSES = 17
IGNORE_LABEL = 255


def _integer_rows(rows: np.ndarray, source: str) -> np.ndarray:
    """Check rows (n, 4) numeric with integral values -> int64 copy."""
    if rows.ndim != 2:
        raise FormatError(f"{source}: expected a 2-D array of rows [x, y, z, label], got ndim={rows.ndim} shape {rows.shape}")
    if rows.shape[1] != 4:
        raise FormatError(f"{source}: expected 4 columns [x, y, z, label], got {rows.shape[1]} (shape {rows.shape})")
    if rows.dtype == bool or not np.issubdtype(rows.dtype, np.number) or np.issubdtype(rows.dtype, np.complexfloating):
        raise FormatError(f"{source}: expected integer values, got dtype {rows.dtype}")
    if np.issubdtype(rows.dtype, np.floating):
        if not np.all(np.isfinite(rows)):
            raise FormatError(f"{source}: rows contain non-finite values")
        if not np.all(rows == np.round(rows)):
            bad = np.argwhere(rows != np.round(rows))[0]
            raise FormatError(f"{source}: expected integer values, row {bad[0]} column {bad[1]} is {rows[bad[0], bad[1]]}")
    return rows.astype(np.int64)


def rows_to_dense(
    rows: np.ndarray,
    grid_shape: tuple[int, int, int] = SURROUNDOCC_GRID_SHAPE,
    num_classes: int = SURROUNDOCC_NUM_CLASSES,
    source: str = "SurroundOcc rows",
) -> np.ndarray:
    """rows (n, 4) [x, y, z, label] -> dense labels (X, Y, Z) uint8; label 0 (noise) -> 255, rest 0.

    ``source`` names the file in error messages. If a voxel appears twice, the later row wins.
    """
    r = _integer_rows(np.asarray(rows), source)
    idx, labels = r[:, :3], r[:, 3]
    shape = np.asarray(grid_shape, dtype=np.int64)
    if len(r):
        if (idx < 0).any():
            row = int(np.argwhere((idx < 0).any(axis=1))[0, 0])
            raise FormatError(f"{source}: negative voxel index in row {row}: {r[row].tolist()}")
        out = (idx >= shape).any(axis=1)
        if out.any():
            row = int(np.argwhere(out)[0, 0])
            raise FormatError(f"{source}: voxel index outside the grid {tuple(grid_shape)} in row {row}: {r[row].tolist()}")
        bad = (labels < 0) | (labels >= num_classes)
        if bad.any():
            row = int(np.argwhere(bad)[0, 0])
            raise FormatError(
                f"{source}: label {int(labels[row])} in row {row} is outside the class set 0..{num_classes - 1}"
            )
    dense = np.zeros(tuple(int(s) for s in grid_shape), dtype=np.uint8)
    dense[idx[:, 0], idx[:, 1], idx[:, 2]] = np.where(labels == 0, IGNORE_LABEL, labels).astype(np.uint8)
    return dense


def read_surroundocc_npy(
    path: str | os.PathLike,
    grid_shape: tuple[int, int, int] = SURROUNDOCC_GRID_SHAPE,
    num_classes: int = SURROUNDOCC_NUM_CLASSES,
) -> np.ndarray:
    """Read a SurroundOcc GT ``.npy`` -> dense labels (X, Y, Z) uint8 (0 empty, 255 noise/ignore)."""
    p = require_file(path, "SurroundOcc ground-truth file")
    try:
        rows = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        why = "unrecognised content; pickles are refused" if "pickle" in str(err) else str(err)
        raise FormatError(f"{p}: not a readable .npy array ({why})") from err
    if not isinstance(rows, np.ndarray):  # an .npz archive saved under a .npy name
        rows.close()
        raise FormatError(f"{p}: expected a .npy array of rows [x, y, z, label], got an .npz archive")
    return rows_to_dense(rows, grid_shape, num_classes, source=str(p))


def dense_to_rows(volume: np.ndarray, num_classes: int = SURROUNDOCC_NUM_CLASSES) -> np.ndarray:
    """Dense labels (X, Y, Z) -> rows (n, 4) int64 [x, y, z, label] in C order of the voxels.

    Empty voxels (0) are omitted; 255 (ignore) is written as label 0 (noise), the file's convention.
    """
    vol = np.asarray(volume)
    if vol.ndim != 3:
        raise ValueError(f"SurroundOcc volume: expected (X, Y, Z), got shape {vol.shape}")
    if vol.dtype == bool or not np.issubdtype(vol.dtype, np.integer):
        raise ValueError(f"SurroundOcc volume: expected an integer dtype, got {vol.dtype}")
    valid = ((vol >= 0) & (vol < num_classes)) | (vol == IGNORE_LABEL)
    if not valid.all():
        bad = tuple(int(i) for i in np.argwhere(~valid)[0])
        raise ValueError(
            f"SurroundOcc volume: label {int(vol[bad])} at {list(bad)} is not in 0..{num_classes - 1} or {IGNORE_LABEL}"
        )
    idx = np.argwhere(vol != 0)
    labels = vol[tuple(idx.T)].astype(np.int64)
    labels[labels == IGNORE_LABEL] = 0
    return np.concatenate([idx.astype(np.int64), labels[:, None]], axis=1)


def write_surroundocc_npy(path: str | os.PathLike, volume: np.ndarray, num_classes: int = SURROUNDOCC_NUM_CLASSES) -> Path:
    """Write dense labels (X, Y, Z) as a SurroundOcc ``.npy`` of int64 rows (atomic)."""
    rows = dense_to_rows(volume, num_classes)
    buf = io.BytesIO()
    np.save(buf, rows, allow_pickle=False)
    return atomic_write(path, lambda fh: fh.write(buf.getvalue()))
