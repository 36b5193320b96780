"""Occ3D-nuScenes ground truth ``labels.npz`` (anchors §2.1) and the model-label mapping.

File: compressed npz with ``semantics``, ``mask_lidar``, ``mask_camera``, each (200, 200, 16) uint8,
ego frame, [x, y, z] order. Semantics 0 = others, 1..16 = the nuScenes classes, 17 = free.
The model always sees "class 0 = empty", so datasets map at the boundary: 17 -> 0, 0 -> 17,
1..16 unchanged (``occ3d_to_model``; ``model_to_occ3d`` is the inverse).
"""

from __future__ import annotations

import io
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.lib.format as npy_format

from hybridocc.data.formats._io import FormatError, atomic_write, require_file
from hybridocc.data.formats.calib import check_intrinsics
from hybridocc.limits import short_repr

OCC3D_GRID_SHAPE = (200, 200, 16)
OCC3D_FREE = 17
OCC3D_OTHERS = 0
OCC3D_NUM_CLASSES = 18
"""Classes in the file (0..17, 17 = free)."""
OCC3D_NUM_MODEL_CLASSES = 18
"""Classes the model predicts after mapping (0 = free/empty, 1..16, 17 = others)."""
OCC3D_KEYS = ("semantics", "mask_lidar", "mask_camera")
IGNORE_LABEL = 255


@dataclass
class Occ3DLabels:
    """semantics (X, Y, Z) uint8 in Occ3D indices (17 = free); masks (X, Y, Z) bool."""

    semantics: np.ndarray
    mask_lidar: np.ndarray
    mask_camera: np.ndarray


def _check_array(arr: np.ndarray, key: str, shape: tuple[int, ...], max_value: int, source: str) -> np.ndarray:
    if tuple(arr.shape) != tuple(shape):
        raise FormatError(f"{source}: '{key}' has shape {tuple(arr.shape)}, expected {tuple(shape)}")
    if not (arr.dtype == bool or np.issubdtype(arr.dtype, np.integer)):
        raise FormatError(f"{source}: '{key}' has dtype {arr.dtype}, expected an integer dtype (uint8)")
    if arr.size and (arr.min() < 0 or arr.max() > max_value):
        raise FormatError(
            f"{source}: '{key}' has values in [{int(arr.min())}, {int(arr.max())}], expected 0..{max_value}"
        )
    return arr


def _member_header(npz: np.lib.npyio.NpzFile, key: str, source: str) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) of one npz member from its .npy header, read before any data is decompressed."""
    with npz.zip.open(f"{key}.npy") as fh:
        version = npy_format.read_magic(fh)
        if version == (1, 0):
            shape, _, dtype = npy_format.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, _, dtype = npy_format.read_array_header_2_0(fh)
        else:
            raise FormatError(f"{source}: '{key}' has an unsupported .npy version {version}")
    return tuple(int(s) for s in shape), dtype


def read_occ3d_npz(path: str | os.PathLike, shape: tuple[int, int, int] = OCC3D_GRID_SHAPE) -> Occ3DLabels:
    """Read an Occ3D ``labels.npz`` -> Occ3DLabels (semantics uint8 0..17, masks bool).

    Shapes and dtypes are checked from the members' headers before anything is decompressed, so a
    malformed (or hostile) archive never allocates more than the expected grid.
    """
    p = require_file(path, "Occ3D labels file")
    try:
        archive = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        why = "unrecognised content; pickles are refused" if "pickle" in str(err) else str(err)
        raise FormatError(f"{p}: not a readable .npz archive ({why})") from err
    if not isinstance(archive, np.lib.npyio.NpzFile):
        got = f"a single array of shape {tuple(archive.shape)}" if isinstance(archive, np.ndarray) else "no archive"
        raise FormatError(
            f"{p}: expected an .npz archive with keys {list(OCC3D_KEYS)} (np.savez), got {got} "
            "(a .npy file saved under the name labels.npz?)"
        )
    try:
        with archive as npz:
            missing = [k for k in OCC3D_KEYS if k not in npz.files]
            if missing:
                raise FormatError(f"{p}: missing key(s) {missing}; found {sorted(npz.files)}")
            for key in OCC3D_KEYS:
                got_shape, dtype = _member_header(npz, key, str(p))
                if got_shape != tuple(shape):
                    raise FormatError(f"{p}: '{key}' has shape {got_shape}, expected {tuple(shape)}")
                if not (dtype == bool or np.issubdtype(dtype, np.integer)) or dtype.itemsize > 8:
                    raise FormatError(f"{p}: '{key}' has dtype {dtype}, expected an integer dtype (uint8)")
            arrays = {k: npz[k] for k in OCC3D_KEYS}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, KeyError, zlib.error) as err:
        if isinstance(err, FormatError):
            raise
        raise FormatError(f"{p}: not a readable .npz archive ({type(err).__name__}: {err})") from err
    sem = _check_array(arrays["semantics"], "semantics", shape, OCC3D_FREE, str(p)).astype(np.uint8)
    ml = _check_array(arrays["mask_lidar"], "mask_lidar", shape, 1, str(p)).astype(bool)
    mc = _check_array(arrays["mask_camera"], "mask_camera", shape, 1, str(p)).astype(bool)
    return Occ3DLabels(semantics=sem, mask_lidar=ml, mask_camera=mc)


def write_occ3d_npz(
    path: str | os.PathLike, semantics: np.ndarray, mask_lidar: np.ndarray, mask_camera: np.ndarray
) -> Path:
    """Write a compressed ``labels.npz`` with exactly the three Occ3D keys, all uint8 (atomic).

    semantics (X, Y, Z) in Occ3D indices 0..17; masks (X, Y, Z) bool or 0/1.
    """
    sem = np.asarray(semantics)
    shape = tuple(sem.shape)
    if len(shape) != 3:
        raise ValueError(f"{path}: semantics must be (X, Y, Z), got shape {shape}")
    arrays = {}
    for key, arr, max_value in (
        ("semantics", sem, OCC3D_FREE),
        ("mask_lidar", np.asarray(mask_lidar), 1),
        ("mask_camera", np.asarray(mask_camera), 1),
    ):
        try:
            arrays[key] = _check_array(arr, key, shape, max_value, str(path)).astype(np.uint8)
        except FormatError as err:
            raise ValueError(str(err)) from None
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return atomic_write(path, lambda fh: fh.write(buf.getvalue()))


def write_occ3d_semantics(path: str | os.PathLike, semantics: np.ndarray) -> Path:
    """Write a prediction as a compressed npz holding one key, ``semantics`` (X, Y, Z) uint8 in Occ3D indices
    (0 = others, 1..16 the nuScenes classes, 17 = free), the labels.npz layout without the masks (atomic).

    Occ3D evaluation code reads ``np.load(path)["semantics"]``; 255 (ignore) and values above 17 are refused.
    """
    sem = np.asarray(semantics)
    if sem.ndim != 3:
        raise ValueError(f"{path}: semantics must be (X, Y, Z), got shape {sem.shape}")
    try:
        sem = _check_array(sem, "semantics", tuple(sem.shape), OCC3D_FREE, str(path)).astype(np.uint8)
    except FormatError as err:
        raise ValueError(str(err)) from None
    buf = io.BytesIO()
    np.savez_compressed(buf, semantics=sem)
    return atomic_write(path, lambda fh: fh.write(buf.getvalue()))


def _lut(pairs: dict[int, int]) -> np.ndarray:
    lut = np.full(256, -1, dtype=np.int16)
    for src, dst in pairs.items():
        lut[src] = dst
    lut[IGNORE_LABEL] = IGNORE_LABEL
    return lut


_TO_MODEL = _lut({**{c: c for c in range(1, 17)}, OCC3D_FREE: 0, OCC3D_OTHERS: 17})
_TO_OCC3D = _lut({**{c: c for c in range(1, 17)}, 0: OCC3D_FREE, 17: OCC3D_OTHERS})


def _apply(lut: np.ndarray, labels: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(labels)
    if not (arr.dtype == bool or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{name}: expected integer labels, got dtype {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() > 255):
        raise ValueError(f"{name}: labels must be in 0..17 or 255, got range [{int(arr.min())}, {int(arr.max())}]")
    out = lut[arr.astype(np.int64)]
    if (out < 0).any():
        bad = int(arr.reshape(-1)[np.argmax(out.reshape(-1) < 0)])
        raise ValueError(f"{name}: label {bad} is not in 0..17 or 255")
    return out.astype(np.uint8)


def occ3d_to_model(semantics: np.ndarray) -> np.ndarray:
    """Occ3D indices -> model indices (any shape) uint8: 17 (free) -> 0, 0 (others) -> 17, 1..16 kept, 255 kept."""
    return _apply(_TO_MODEL, semantics, "occ3d_to_model")


def model_to_occ3d(labels: np.ndarray) -> np.ndarray:
    """Inverse of ``occ3d_to_model``: 0 -> 17 (free), 17 -> 0 (others), 1..16 kept, 255 kept."""
    return _apply(_TO_OCC3D, labels, "model_to_occ3d")


# ------------------------------------------------------------------------ the release's own index
OCC3D_SPLITS = ("train", "val", "test", "mini_train", "mini_val")


def _ann_path(value, base_dirs: list[Path], where: str) -> str:
    if not isinstance(value, str) or not value:
        raise FormatError(f"{where}: expected a non-empty path string, got {short_repr(value)}")
    p = Path(value)
    if p.is_absolute():
        return str(p)
    for base in base_dirs:
        if (base / p).exists():
            return str(base / p)
    return str(base_dirs[0] / p)


def _has_pose(pose) -> bool:
    return isinstance(pose, dict) and "translation" in pose and "rotation" in pose


def read_occ3d_annotations(path: str | os.PathLike, split: str, data_root: str | os.PathLike | None = None):
    """Occ3D-nuScenes release index ``annotations.json`` -> list of SampleRecord (frames in scene order).

    Layout: ``{"train_split": [scene, ...], "val_split": [...], "scene_infos": {scene: {token: frame}}}``
    with frame = ``{"timestamp", "ego_pose", "gt_path", "prev", "next", "camera_sensor": {CAM_*:
    {"img_path", "intrinsic" (3x3), "extrinsic": {"translation", "rotation" (w, x, y, z)}, "ego_pose"}}}``;
    camera extrinsics are camera -> ego (at the camera's time). Relative ``img_path`` / ``gt_path`` resolve
    against the json's folder, then ``data_root``. The index has no LiDAR: records carry lidar_path '' and
    lidar2ego = I, so their "lidar" frame IS the key-frame ego frame, the Occ3D grid frame:
    lidar2cam = inv(cam2ego) inv(ego_cam2global) ego_key2global when the frame's and the camera's
    ``ego_pose`` are both given (the ego moves between the key frame and each camera's exposure, as
    BEVDet's sensor -> key-ego transform accounts for), else inv(cam2ego).
    Frames of a scene follow the prev -> next chain when it is complete, else the file's order.
    """
    import json

    from hybridocc.data.formats.nuscenes_infos import CameraRecord, SampleRecord, pose_matrix, timestamp_seconds

    p = require_file(path, "Occ3D annotations.json")
    try:
        with open(p, encoding="utf-8") as fh:
            data = json.load(fh)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise FormatError(f"{p}: not a readable JSON file ({err})") from err
    if not isinstance(data, dict) or not isinstance(data.get("scene_infos"), dict):
        raise FormatError(f"{p}: expected a JSON object with 'scene_infos' (the Occ3D annotations.json layout)")
    key = f"{split}_split"
    if split not in OCC3D_SPLITS or not isinstance(data.get(key), list):
        have = sorted(k for k in data if k.endswith("_split"))
        raise FormatError(f"{p}: no scene list {key!r} (split must be one of {OCC3D_SPLITS}; the file has {short_repr(have)})")
    bases = [p.parent] + ([Path(data_root)] if data_root else [])
    records = []
    for scene in data[key]:
        frames = data["scene_infos"].get(scene)
        if not isinstance(frames, dict):
            raise FormatError(f"{p}: scene {short_repr(scene)} of {key} has no entry in scene_infos")
        order = list(frames)
        first = [t for t, f in frames.items() if isinstance(f, dict) and not f.get("prev")]
        if len(first) == 1:
            chain, tok = [], first[0]
            while tok in frames and tok not in chain:
                chain.append(tok)
                tok = frames[tok].get("next") or ""
            if len(chain) == len(frames):
                order = chain
        for token in order:
            frame = frames[token]
            where = f"{p}: scene {scene}, frame {token}"
            if not isinstance(frame, dict) or not isinstance(frame.get("camera_sensor"), dict):
                raise FormatError(f"{where}: expected a frame object with 'camera_sensor'")
            cams = []
            for name, cam in frame["camera_sensor"].items():
                cw = f"{where}, camera {name}"
                try:
                    ext = cam["extrinsic"]
                    cam2ego = pose_matrix(ext["translation"], ext["rotation"], f"{cw} extrinsic")
                    k = np.asarray(cam["intrinsic"], dtype=np.float64)
                except (KeyError, TypeError, ValueError) as err:
                    raise FormatError(
                        f"{cw}: needs 'intrinsic' (3x3) and 'extrinsic' {{translation, rotation}} "
                        f"({short_repr(str(err), 80)[1:-1]})"
                    ) from None
                k = check_intrinsics(k, f"{cw} intrinsic")
                ego2cam = np.linalg.inv(cam2ego)
                key_pose, cam_pose = frame.get("ego_pose"), cam.get("ego_pose")
                if _has_pose(key_pose) and _has_pose(cam_pose):
                    key2global = pose_matrix(key_pose["translation"], key_pose["rotation"], f"{where} ego_pose")
                    cam_ego2global = pose_matrix(cam_pose["translation"], cam_pose["rotation"], f"{cw} ego_pose")
                    ego2cam = ego2cam @ np.linalg.inv(cam_ego2global) @ key2global
                cams.append(CameraRecord(name, _ann_path(cam.get("img_path"), bases, f"{cw} img_path"), k, ego2cam))
            gt = _ann_path(frame.get("gt_path") or f"gts/{scene}/{token}/labels.npz", bases, f"{where} gt_path")
            ego = frame.get("ego_pose")
            e2g = pose_matrix(ego["translation"], ego["rotation"], f"{where} ego_pose") if _has_pose(ego) else None
            records.append(SampleRecord(token=str(token), lidar_path="", occ_path=gt, cameras=cams,
                                        lidar2ego=np.eye(4),
                                        timestamp=timestamp_seconds(frame.get("timestamp", 0), 1e6,
                                                                    f"{where} timestamp"),
                                        ego2global=e2g, scene=str(scene)))
    return records
