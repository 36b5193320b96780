"""A user's own camera rig for ``hybridocc predict --cameras``: one JSON file listing, per camera, the image,
its pinhole intrinsics and the camera -> grid-frame pose.

Layout::

    {"cameras": [{"name": "CAM_FRONT", "image": "front.jpg",
                  "intrinsics": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                  "cam2grid": [[r11, r12, r13, tx], [r21, r22, r23, ty], [r31, r32, r33, tz], [0, 0, 0, 1]]},
                 ...]}

The grid frame is the one the checkpoint was trained in (LiDAR for nuScenes / SurroundOcc / the synthetic
benchmark, ego for Occ3D, velodyne for SemanticKITTI); camera axes are OpenCV's (x right, y down, z forward).
Relative image paths resolve against the JSON file's folder. Any number of cameras (>= 1), names unique.
An optional top-level ``"token"`` names the output files (default: the JSON file's stem).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

from hybridocc.data.formats._io import FormatError
from hybridocc.data.formats.calib import check_intrinsics, check_rigid
from hybridocc.data.formats.nuscenes_infos import CameraRecord, SampleRecord

MAX_RIG_BYTES = 1 << 20
"""Largest camera JSON read (1 MiB: a rig of hundreds of cameras is a few tens of KB)."""
MAX_CAMERAS = 64
CAMERA_KEYS = ("name", "image", "intrinsics", "cam2grid")


def _matrix(value: Any, shape: tuple[int, int], where: str) -> np.ndarray:
    """A JSON nested list of numbers -> float64 array of ``shape`` (one-line FormatError otherwise)."""
    rows = value if isinstance(value, list) else None
    if rows is None or len(rows) != shape[0] or any(not isinstance(r, list) or len(r) != shape[1] for r in rows):
        got = _shape_of(value)
        raise FormatError(f"{where}: expected a {shape[0]}x{shape[1]} list of number lists, got {got}")
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for r in rows for v in r):
        raise FormatError(f"{where}: expected numbers only (no strings, booleans or nulls)")
    arr = np.asarray(rows, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise FormatError(f"{where}: contains non-finite values")
    return arr


def _shape_of(value: Any) -> str:
    if isinstance(value, list):
        inner = {len(r) if isinstance(r, list) else type(r).__name__ for r in value[:16]}
        return f"a list of {len(value)} rows (row lengths / types {sorted(map(str, inner))})"
    return type(value).__name__


def _image_hw(path: Path, where: str) -> tuple[int, int]:
    """(H, W) from the image header (the full decode happens later, in the dataset)."""
    if not path.is_file():
        raise FileNotFoundError(f"{where}: image file not found: {path}")
    try:
        with Image.open(path) as img:
            w, h = img.size
    except (UnidentifiedImageError, OSError, Image.DecompressionBombError) as err:
        raise FormatError(f"{where}: {path} is not a readable image ({type(err).__name__})") from None
    return int(h), int(w)


def read_camera_rig(path: str | os.PathLike) -> SampleRecord:
    """Read a camera JSON -> one SampleRecord (token, cameras in file order; ``lidar2cam`` holds grid2cam =
    inv(cam2grid), (4, 4) float64; ``cam_intrinsic`` (3, 3) float64; no LiDAR, no GT).

    Every problem is one FormatError / FileNotFoundError line naming the file and the field: unreadable
    JSON, a missing key, a matrix of the wrong shape, a pose that is not rigid, a missing or unreadable
    image, or a K that does not fit its image (principal point outside it, focal length far from its size).
    """
    p = Path(os.fspath(path))
    if not p.is_file():
        raise FileNotFoundError(f"{p}: camera file not found")
    size = p.stat().st_size
    if size > MAX_RIG_BYTES:
        raise FormatError(f"{p}: {size} bytes, more than the {MAX_RIG_BYTES} a camera JSON may have")
    try:
        data = json.loads(p.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as err:
        raise FormatError(f"{p}: not UTF-8 text (byte {err.start})") from None
    except json.JSONDecodeError as err:
        raise FormatError(f"{p}: not valid JSON ({err.msg} at line {err.lineno}, column {err.colno})") from None
    except RecursionError:
        raise FormatError(f"{p}: JSON nested too deeply") from None
    if not isinstance(data, dict):
        raise FormatError(f"{p}: expected a JSON object {{\"cameras\": [...]}}, got {type(data).__name__}")
    if "cameras" not in data:
        raise FormatError(f"{p}: missing key 'cameras' (found {sorted(map(str, data))[:8]})")
    cams = data["cameras"]
    if not isinstance(cams, list) or not cams:
        raise FormatError(f"{p}: 'cameras' must be a non-empty list of camera objects, got {_shape_of(cams)}")
    if len(cams) > MAX_CAMERAS:
        raise FormatError(f"{p}: 'cameras' lists {len(cams)} cameras, at most {MAX_CAMERAS} are accepted")
    token = data.get("token", p.stem)
    if not isinstance(token, str):
        raise FormatError(f"{p}: 'token' must be a string, got {type(token).__name__}")
    records, seen = [], {}
    for i, cam in enumerate(cams):
        where = f"{p}: cameras[{i}]"
        if not isinstance(cam, dict):
            raise FormatError(f"{where}: expected an object with keys {list(CAMERA_KEYS)}, got {type(cam).__name__}")
        missing = [k for k in CAMERA_KEYS if k not in cam]
        if missing:
            raise FormatError(f"{where}: missing key '{missing[0]}' (each camera needs {list(CAMERA_KEYS)})")
        name = cam["name"]
        if not isinstance(name, str) or not name.strip():
            raise FormatError(f"{where}.name: expected a non-empty string, got {name!r:.40}")
        if name in seen:
            raise FormatError(f"{where}.name: {name!r} is also the name of cameras[{seen[name]}]; names must be unique")
        seen[name] = i
        image = cam["image"]
        if not isinstance(image, str) or not image:
            raise FormatError(f"{where}.image: expected an image path string, got {type(image).__name__}")
        img_path = Path(image) if os.path.isabs(image) else p.parent / image
        hw = _image_hw(img_path, f"{where}.image")
        k = _matrix(cam["intrinsics"], (3, 3), f"{where}.intrinsics")
        check_intrinsics(k, f"{where}.intrinsics (for the {hw[1]}x{hw[0]} image {img_path.name})", hw)
        cam2grid = _matrix(cam["cam2grid"], (4, 4), f"{where}.cam2grid")
        check_rigid(cam2grid, f"{where}.cam2grid")
        grid2cam = np.eye(4)
        grid2cam[:3, :3] = cam2grid[:3, :3].T
        grid2cam[:3, 3] = -cam2grid[:3, :3].T @ cam2grid[:3, 3]
        records.append(CameraRecord(name=name, image_path=str(img_path), cam_intrinsic=k, lidar2cam=grid2cam))
    return SampleRecord(token=token, lidar_path="", occ_path="", cameras=records)


def write_camera_rig(path: str | os.PathLike, cameras: list[dict], token: str | None = None) -> Path:
    """Write a camera JSON (atomic): cameras = [{"name", "image", "intrinsics" (3, 3), "cam2grid" (4, 4)}];
    arrays are written as nested lists of floats (repr precision: reading gives the same float64 values)."""
    from hybridocc.fileio import write_json

    rows = []
    for cam in cameras:
        rows.append({"name": str(cam["name"]), "image": str(cam["image"]),
                     "intrinsics": np.asarray(cam["intrinsics"], dtype=np.float64).tolist(),
                     "cam2grid": np.asarray(cam["cam2grid"], dtype=np.float64).tolist()})
    payload: dict[str, Any] = {"cameras": rows}
    if token is not None:
        payload["token"] = str(token)
    return write_json(path, payload)
