"""nuScenes info pkls in both layouts, read into one record type.

(a) Legacy BEVFormer / SurroundOcc / mmdet3d v0.x layout (anchors §1.4): ``{infos: [...], metadata}``
    or a bare list; each info has ``cams[CAM]`` with ``data_path``, ``cam_intrinsic`` (3, 3),
    ``sensor2lidar_rotation`` (3, 3) / ``sensor2lidar_translation`` (3,) (p_lidar = R p_cam + t) or a
    ``lidar2cam`` (4, 4); ``lidar_path``; optional ``occ_path`` (SurroundOcc) or ``occ_gt_path``
    (Occ3D); ``lidar2ego_translation`` / ``lidar2ego_rotation`` (quaternion w, x, y, z);
    ``token``; ``timestamp`` (int, microseconds).
(b) mmdet3d v1 layout: ``{metainfo, data_list}``; ``images[CAM]`` with ``img_path``, ``cam2img``,
    ``lidar2cam``; ``lidar_points`` with ``lidar_path``, ``lidar2ego``; ``timestamp`` (float, s).

Path resolution (no file has to exist at load time; datasets check existence when they read):
- absolute paths are kept.
- pkls written by ``write_legacy_infos`` (``metadata['path_base'] == 'pkl_dir'``): relative paths are
  joined to ``data_root`` if given, else to the pkl's folder.
- other legacy pkls: with ``data_root``, the first existing of ``data_root/p`` and ``data_root/q``
  where q is p without a leading ``data/<name>/`` (BEVFormer's ``./data/nuscenes/samples/...``), else
  ``data_root/q`` (or ``data_root/p`` when p has no such prefix). Without ``data_root``: the first
  existing of ``<pkl folder>/p`` and p relative to the working directory, else p is kept as written
  when it starts with ``data/`` (BEVFormer convention: relative to the repo root), else
  ``<pkl folder>/p``.
- v1 pkls store bare file names relative to a per-sensor folder: with base = ``data_root`` or the pkl
  folder, the first existing of ``base/name``, ``base/samples/<SENSOR>/name``, ``<pkl folder>/name``,
  else ``base/name``.
- ``occ_root`` (if given) replaces ``data_root`` for ground-truth paths (SurroundOcc keeps them in a
  sibling ``nuscenes_occ`` folder).

Timestamps are returned in seconds (legacy microseconds are divided by 1e6).
"""

from __future__ import annotations

import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hybridocc.data.batch import CAMERA_ORDER
from hybridocc.data.formats._io import FormatError, atomic_write, as_path
from hybridocc.data.formats.calib import check_intrinsics, check_rigid, check_rotation
from hybridocc.data.formats.safe_pickle import safe_load_pickle
from hybridocc.geometry import intrinsic_4x4, lidar2cam_from_sensor2lidar, lidar2img_from_v1
from hybridocc.limits import short_repr

PATH_BASE_KEY = "path_base"
PATH_BASE_PKL_DIR = "pkl_dir"


def timestamp_seconds(value: Any, scale: float, name: str) -> float:
    """A timestamp field (a number; ``scale`` = its units per second, e.g. 1e6 for microseconds) in
    seconds; anything else is a FormatError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise FormatError(f"{name}: expected a number, got {short_repr(value)}")
    seconds = float(value) / scale
    if not np.isfinite(seconds):
        raise FormatError(f"{name}: expected a finite number, got {short_repr(value)}")
    return seconds


# ------------------------------------------------------------------------------------ poses
def _matrix(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise FormatError(f"{name}: expected a numeric array of shape {shape} ({short_repr(str(err))[1:-1]})") from None
    if arr.shape != shape:
        raise FormatError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise FormatError(f"{name}: contains non-finite values")
    return arr


def quaternion_to_rotation(rotation_wxyz: Any, name: str = "rotation") -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> rotation matrix (3, 3). Norm must be 1 within 1e-3."""
    q = _matrix(rotation_wxyz, (4,), name)
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 1e-3:
        raise FormatError(f"{name}: quaternion (w, x, y, z) must have unit norm, got norm {norm:.6f}")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quaternion(rotation: Any, name: str = "rotation") -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion (w, x, y, z) with w >= 0."""
    r = _matrix(rotation, (3, 3), name)
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise FormatError(f"{name}: not a rotation matrix (R R^T != I or det < 0)")
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def pose_matrix(translation: Any, rotation_wxyz: Any, name: str = "pose") -> np.ndarray:
    """Translation (3,) + quaternion (w, x, y, z) -> 4x4 float64 (p_parent = R p_child + t)."""
    m = np.eye(4)
    m[:3, :3] = quaternion_to_rotation(rotation_wxyz, f"{name} rotation")
    m[:3, 3] = _matrix(np.asarray(translation, dtype=np.float64).reshape(-1), (3,), f"{name} translation")
    return m


def ego2lidar_from_lidar2ego(lidar2ego: Any) -> np.ndarray:
    """Invert a rigid lidar2ego (4, 4) -> ego2lidar (4, 4) (Occ3D grids are in the ego frame)."""
    m = _matrix(lidar2ego, (4, 4), "lidar2ego")
    r, t = m[:3, :3], m[:3, 3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t
    return out


# ---------------------------------------------------------------------------------- records
@dataclass
class CameraRecord:
    """One camera of a sample. cam_intrinsic (3, 3) float64; lidar2cam (4, 4) float64 (LiDAR -> OpenCV cam)."""

    name: str
    image_path: str
    cam_intrinsic: np.ndarray
    lidar2cam: np.ndarray

    def __post_init__(self) -> None:
        self.cam_intrinsic = _matrix(self.cam_intrinsic, (3, 3), f"camera {self.name} cam_intrinsic")
        self.lidar2cam = _matrix(self.lidar2cam, (4, 4), f"camera {self.name} lidar2cam")

    @property
    def lidar2img(self) -> np.ndarray:
        """(4, 4) float64 LiDAR -> original image pixels (u*d, v*d, d, 1)."""
        return lidar2img_from_v1(self.lidar2cam, self.cam_intrinsic)


@dataclass
class SampleRecord:
    """One key-frame. lidar2ego (4, 4) float64 or None; timestamp in seconds; '' for absent paths;
    lidar_dims: float32 features per LiDAR point as the infos state it (v1 ``num_pts_feats``), 0 = not stated;
    ego2global (4, 4) float64 or None and scene (scene token or name, '' if not stated): where the infos
    give them (RayIoU casts from the LiDAR positions of the scene's other frames)."""

    token: str
    lidar_path: str
    occ_path: str
    cameras: list[CameraRecord] = field(default_factory=list)
    lidar2ego: np.ndarray | None = None
    timestamp: float = 0.0
    lidar_dims: int = 0
    ego2global: np.ndarray | None = None
    scene: str = ""

    def __post_init__(self) -> None:
        if self.lidar2ego is not None:
            self.lidar2ego = _matrix(self.lidar2ego, (4, 4), f"sample {self.token} lidar2ego")
        if self.ego2global is not None:
            self.ego2global = _matrix(self.ego2global, (4, 4), f"sample {self.token} ego2global")
        self.scene = str(self.scene or "")
        self.timestamp = float(self.timestamp)

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @property
    def lidar2img(self) -> np.ndarray:
        """(N, 4, 4) float64, camera order."""
        return np.stack([c.lidar2img for c in self.cameras]) if self.cameras else np.zeros((0, 4, 4))


def order_cameras(names: list[str]) -> list[str]:
    """nuScenes cameras in CAMERA_ORDER first, then any other camera in the order given."""
    known = [n for n in CAMERA_ORDER if n in names]
    return known + [n for n in names if n not in CAMERA_ORDER]


# ------------------------------------------------------------------------------- resolution
@dataclass(frozen=True)
class _Resolver:
    pkl_dir: Path
    data_root: Path | None
    pkl_relative: bool

    def with_root(self, root: Path | None) -> "_Resolver":
        return _Resolver(self.pkl_dir, root if root is not None else self.data_root, self.pkl_relative)

    def legacy(self, value: Any, field_name: str) -> str:
        p = _clean(value, field_name)
        if not p or os.path.isabs(p):
            return p
        if self.pkl_relative:
            return os.path.normpath((self.data_root or self.pkl_dir) / p)
        parts = Path(p).parts
        stripped = str(Path(*parts[2:])) if len(parts) > 2 and parts[0] == "data" else None
        if self.data_root is not None:
            cands = [self.data_root / p] + ([self.data_root / stripped] if stripped else [])
            fallback = cands[-1]
        else:
            cands = [self.pkl_dir / p, Path(p)]
            fallback = Path(p) if parts[0] == "data" else self.pkl_dir / p
        return str(next((c for c in cands if c.exists()), fallback))

    def v1(self, value: Any, sensor: str, field_name: str) -> str:
        p = _clean(value, field_name)
        if not p or os.path.isabs(p):
            return p
        base = self.data_root or self.pkl_dir
        cands = [base / p, base / "samples" / sensor / p, self.pkl_dir / p]
        return str(next((c for c in cands if c.exists()), cands[0]))


def _clean(value: Any, field_name: str) -> str:
    if value is None:
        return ""
    if not isinstance(value, (str, os.PathLike)):
        raise FormatError(f"{field_name}: expected a path string, got {type(value).__name__}")
    p = os.fspath(value)
    while p.startswith("./"):
        p = p[2:]
    return p


# ----------------------------------------------------------------------------------- loading
def _get(d: Any, key: str, where: str) -> Any:
    if not isinstance(d, dict):
        raise FormatError(f"{where}: expected a dict, got {type(d).__name__}")
    if key not in d:
        raise FormatError(f"{where}: missing key '{key}' (found {sorted(map(str, d))})")
    return d[key]


def _legacy_camera(cam: dict, name: str, where: str, res: _Resolver) -> CameraRecord:
    k = check_intrinsics(_matrix(_get(cam, "cam_intrinsic", where), (3, 3), f"{where}.cam_intrinsic"),
                         f"{where}.cam_intrinsic")
    if "lidar2cam" in cam:
        l2c = check_rigid(_matrix(cam["lidar2cam"], (4, 4), f"{where}.lidar2cam"), f"{where}.lidar2cam")
    else:
        rot = _matrix(_get(cam, "sensor2lidar_rotation", where), (3, 3), f"{where}.sensor2lidar_rotation")
        trans = _matrix(np.asarray(_get(cam, "sensor2lidar_translation", where), dtype=object).reshape(-1).tolist(),
                        (3,), f"{where}.sensor2lidar_translation")
        check_rotation(rot, f"{where}.sensor2lidar_rotation")
        l2c = lidar2cam_from_sensor2lidar(rot, trans)
    path = res.legacy(_get(cam, "data_path", where), f"{where}.data_path")
    return CameraRecord(name=name, image_path=path, cam_intrinsic=k, lidar2cam=l2c)


def _cameras_dict(d: Any, key: str, where: str) -> dict:
    """d[key], the dict of a sample's cameras by name (FormatError naming where.key otherwise)."""
    cams = _get(d, key, where)
    if not isinstance(cams, dict):
        raise FormatError(f"{where}.{key}: expected a dict of cameras, got {type(cams).__name__}")
    return cams


def _legacy_sample(
    info: Any, where: str, res: _Resolver, occ_res: _Resolver, fix_v1_lidar2cam: bool = False
) -> SampleRecord:
    """Legacy info dict -> SampleRecord (fix_v1_lidar2cam is unused: legacy infos store sensor2lidar)."""
    cams = _cameras_dict(info, "cams", where)
    cameras = [_legacy_camera(cams[n], n, f"{where}.cams[{n}]", res) for n in order_cameras(list(cams))]
    l2e = None
    if "lidar2ego_translation" in info and "lidar2ego_rotation" in info:
        l2e = pose_matrix(info["lidar2ego_translation"], info["lidar2ego_rotation"], f"{where}.lidar2ego")
    e2g = None
    if "ego2global_translation" in info and "ego2global_rotation" in info:
        e2g = _optional_pose(lambda: pose_matrix(info["ego2global_translation"], info["ego2global_rotation"],
                                                 "ego2global"))
    occ = info.get("occ_path") or info.get("occ_gt_path") or ""
    ts = info.get("timestamp", 0)
    return SampleRecord(
        token=str(info.get("token", "")),
        lidar_path=res.legacy(info.get("lidar_path", ""), f"{where}.lidar_path"),
        occ_path=occ_res.legacy(occ, f"{where}.occ_path"),
        cameras=cameras,
        lidar2ego=l2e,
        timestamp=timestamp_seconds(ts, 1e6, f"{where}.timestamp"),
        ego2global=e2g,
        scene=_scene(info, occ),
    )


def _optional_pose(build) -> np.ndarray | None:
    """An ego pose only RayIoU's origins read: None (current frame only) when it is malformed, so it never
    stops a dataset from loading."""
    try:
        return build()
    except FormatError:
        return None


def _scene(info: dict, occ_path: Any = "") -> str:
    """The scene an info belongs to: its scene_token or scene_name (BEVFormer / BEVDet infos), else the
    ``<scene>`` folder of an Occ3D GT path ``.../<scene>/<token>/labels.npz``; '' if none."""
    value = info.get("scene_token") or info.get("scene_name") or ""
    if isinstance(value, str) and value:
        return value
    parts = Path(occ_path).parts if isinstance(occ_path, str) and occ_path else ()
    if len(parts) >= 3 and parts[-1] == "labels.npz" and parts[-2] == str(info.get("token", "")):
        return parts[-3]
    return ""


def _v1_camera(img: dict, name: str, where: str, res: _Resolver, l2c: np.ndarray) -> CameraRecord:
    try:
        k_raw = np.asarray(_get(img, "cam2img", where), dtype=np.float64)
    except (TypeError, ValueError):
        raise FormatError(f"{where}.cam2img: expected a numeric matrix") from None
    if k_raw.shape not in ((3, 3), (3, 4), (4, 4)):
        raise FormatError(f"{where}.cam2img: expected shape (3, 3), (3, 4) or (4, 4), got {k_raw.shape}")
    k4 = intrinsic_4x4(_matrix(k_raw, k_raw.shape, f"{where}.cam2img"))
    k3, offset = check_intrinsics(k4[:3, :3], f"{where}.cam2img"), k4[:3, 3]
    if np.any(offset != 0):  # fold a projection offset (e.g. KITTI P2 baseline) into lidar2cam, losslessly
        shift = np.eye(4)
        shift[:3, 3] = np.linalg.solve(k3, offset)
        l2c = shift @ l2c
    path = res.v1(_get(img, "img_path", where), name, f"{where}.img_path")
    return CameraRecord(name=name, image_path=path, cam_intrinsic=k3, lidar2cam=l2c)


def _fixed_lidar2cam(l2c: np.ndarray) -> np.ndarray:
    """Undo the pre-PR-#2110 mmdet3d conversion: stored t = -t_cam2lidar, correct t = -R^-1 t_cam2lidar."""
    out = l2c.copy()
    out[:3, 3] = l2c[:3, :3] @ l2c[:3, 3]
    return out


def _has_pre_2110_lidar2cam(l2cs: list[np.ndarray], c2es: list[np.ndarray], l2e: np.ndarray) -> bool:
    """True if the stored lidar2cam translations are far (> 0.5 m on average) from the static calibration
    inv(cam2ego) @ lidar2ego while the bug-corrected ones are at least twice as close. The static chain
    ignores ego motion between the camera and LiDAR timestamps (a few tens of cm at driving speed)."""
    stored, fixed = [], []
    for l2c, c2e in zip(l2cs, c2es):
        static = (np.linalg.inv(c2e) @ l2e)[:3, 3]
        stored.append(np.linalg.norm(l2c[:3, 3] - static))
        fixed.append(np.linalg.norm(_fixed_lidar2cam(l2c)[:3, 3] - static))
    return float(np.mean(stored)) > 0.5 and float(np.mean(fixed)) < 0.5 * float(np.mean(stored))


def _v1_sample(
    entry: Any, where: str, res: _Resolver, occ_res: _Resolver, fix_v1_lidar2cam: bool = False
) -> SampleRecord:
    images = _cameras_dict(entry, "images", where)
    names = [n for n in order_cameras(list(images)) if isinstance(images[n], dict) and images[n].get("img_path")]
    lidar = entry.get("lidar_points") or {}
    l2e = lidar.get("lidar2ego")
    if l2e is not None:
        l2e = check_rigid(_matrix(l2e, (4, 4), f"{where}.lidar_points.lidar2ego"), f"{where}.lidar_points.lidar2ego")
    l2cs = [check_rigid(_matrix(_get(images[n], "lidar2cam", f"{where}.images[{n}]"), (4, 4),
                                f"{where}.images[{n}].lidar2cam"), f"{where}.images[{n}].lidar2cam")
            for n in names]
    c2es = [images[n].get("cam2ego") for n in names]
    if l2e is not None and names and all(c is not None for c in c2es):
        c2es = [check_rigid(_matrix(c, (4, 4), f"{where}.images[{n}].cam2ego"), f"{where}.images[{n}].cam2ego")
                for c, n in zip(c2es, names)]
        if _has_pre_2110_lidar2cam(l2cs, c2es, l2e):
            if not fix_v1_lidar2cam:
                raise FormatError(
                    f"{where}.images[*].lidar2cam: translations disagree with cam2ego/lidar2ego by ~1 m and match "
                    "the known mmdet3d update_infos_to_v2 bug (translation stored as -t instead of -R^-1 t, fixed "
                    "in mmdet3d PR #2110): re-convert the infos, or set the config key data.fix_v1_lidar2cam=true "
                    "(--set data.fix_v1_lidar2cam=true) to correct them on load"
                )
            l2cs = [_fixed_lidar2cam(m) for m in l2cs]
    cameras = [_v1_camera(images[n], n, f"{where}.images[{n}]", res, m) for n, m in zip(names, l2cs)]
    occ = entry.get("occ_path") or entry.get("occ_gt_path") or ""
    return SampleRecord(
        token=str(entry.get("token", entry.get("sample_idx", ""))),
        lidar_path=res.v1(lidar.get("lidar_path", ""), "LIDAR_TOP", f"{where}.lidar_points.lidar_path"),
        occ_path=occ_res.legacy(occ, f"{where}.occ_path"),
        cameras=cameras,
        lidar2ego=l2e,
        timestamp=timestamp_seconds(entry.get("timestamp", 0.0), 1.0, f"{where}.timestamp"),
        lidar_dims=_lidar_dims(lidar.get("num_pts_feats"), f"{where}.lidar_points.num_pts_feats"),
        ego2global=None if entry.get("ego2global") is None else _optional_pose(
            lambda: check_rigid(_matrix(entry["ego2global"], (4, 4), "ego2global"), "ego2global")),
        scene=_scene(entry, occ),
    )


def _lidar_dims(value: Any, name: str) -> int:
    """The infos' float32 features per LiDAR point (0 = not stated)."""
    if value is None:
        return 0
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 3 <= int(value) <= 64:
        raise FormatError(f"{name}: expected an integer number of float32 features per point (3..64), got {short_repr(value)}")
    return int(value)


def load_infos(
    path: str | os.PathLike,
    data_root: str | os.PathLike | None = None,
    occ_root: str | os.PathLike | None = None,
    fix_v1_lidar2cam: bool = False,
) -> list[SampleRecord]:
    """Read a legacy or mmdet3d-v1 nuScenes info pkl -> SampleRecords (paths resolved, see module doc).

    v1 pkls converted by mmdet3d before PR #2110 (Dec 2022) store a wrong lidar2cam translation; when
    ``cam2ego`` and ``lidar2ego`` are present this is detected and raises, unless ``fix_v1_lidar2cam``
    (config key ``data.fix_v1_lidar2cam``). Calibration is checked on load: intrinsics (fx, fy > 0, last
    row 0 0 1) and rotations (|R^T R - I| < 1e-3, det +1); a bad one raises FormatError naming the pkl.
    """
    return load_infos_with_metadata(path, data_root, occ_root, fix_v1_lidar2cam)[0]


def load_infos_with_metadata(
    path: str | os.PathLike,
    data_root: str | os.PathLike | None = None,
    occ_root: str | os.PathLike | None = None,
    fix_v1_lidar2cam: bool = False,
) -> tuple[list[SampleRecord], dict]:
    """:func:`load_infos` plus the pkl's metadata dict (legacy ``metadata``, v1 ``metainfo``; {} if none).

    The synthetic benchmark's metadata carries ``grid`` = {lo, hi, shape}: the grid its GT is written on.
    """
    p = as_path(path)
    data = safe_load_pickle(p)
    meta = data.get("metadata", data.get("metainfo")) if isinstance(data, dict) else None
    meta = dict(meta) if isinstance(meta, dict) else {}
    root = None if data_root is None else as_path(data_root)
    oroot = None if occ_root is None else as_path(occ_root)
    if isinstance(data, dict) and "data_list" in data:
        entries, build, prefix = data["data_list"], _v1_sample, "data_list"
        pkl_rel = False
    elif isinstance(data, dict) and "infos" in data:
        entries, build, prefix = data["infos"], _legacy_sample, "infos"
        meta = data.get("metadata")
        pkl_rel = isinstance(meta, dict) and meta.get(PATH_BASE_KEY) == PATH_BASE_PKL_DIR
    elif isinstance(data, list) and all(isinstance(e, dict) and "cams" in e for e in data):
        entries, build, prefix, pkl_rel = data, _legacy_sample, "infos", False
    else:
        found = sorted(map(str, data)) if isinstance(data, dict) else f"a {type(data).__name__}"
        raise FormatError(
            f"{p}: not a nuScenes info pkl: expected {{'infos', 'metadata'}} (legacy), a list of infos with "
            f"'cams', or {{'metainfo', 'data_list'}} (mmdet3d v1); top-level keys found: {found if isinstance(found, str) else short_repr(found)}"
        )
    if not isinstance(entries, list):
        raise FormatError(f"{p}: '{prefix}' must be a list, got {type(entries).__name__}")
    res = _Resolver(p.parent, root, pkl_rel)
    occ_res = res.with_root(oroot)
    records = []
    for i, entry in enumerate(entries):
        try:
            records.append(build(entry, f"{prefix}[{i}]", res, occ_res, fix_v1_lidar2cam))
        except FormatError as err:
            raise FormatError(f"{p}: {err}") from None
    return records, meta


# ----------------------------------------------------------------------------------- writing
def _relative(path: str, pkl_dir: Path) -> str:
    if not path:
        return ""
    return os.path.relpath(os.path.abspath(path), os.path.abspath(pkl_dir))


def _legacy_info(rec: SampleRecord, pkl_dir: Path) -> dict:
    cams = {}
    for cam in rec.cameras:
        cam2lidar = np.linalg.inv(cam.lidar2cam)
        cams[cam.name] = {
            "data_path": _relative(cam.image_path, pkl_dir),
            "type": cam.name,
            "cam_intrinsic": np.array(cam.cam_intrinsic, dtype=np.float64),
            "sensor2lidar_rotation": np.array(cam2lidar[:3, :3], dtype=np.float64),
            "sensor2lidar_translation": np.array(cam2lidar[:3, 3], dtype=np.float64),
        }
    info = {
        "token": rec.token,
        "lidar_path": _relative(rec.lidar_path, pkl_dir),
        "occ_path": _relative(rec.occ_path, pkl_dir),
        "cams": cams,
        "timestamp": int(round(rec.timestamp * 1e6)),
    }
    if rec.lidar2ego is not None:
        info["lidar2ego_translation"] = [float(v) for v in rec.lidar2ego[:3, 3]]
        info["lidar2ego_rotation"] = [float(v) for v in rotation_to_quaternion(rec.lidar2ego[:3, :3], "lidar2ego")]
    if rec.ego2global is not None:
        info["ego2global_translation"] = [float(v) for v in rec.ego2global[:3, 3]]
        info["ego2global_rotation"] = [float(v) for v in rotation_to_quaternion(rec.ego2global[:3, :3], "ego2global")]
    if rec.scene:
        info["scene_token"] = rec.scene
    return info


def write_legacy_infos(path: str | os.PathLike, records: list[SampleRecord], metadata: dict | None = None) -> Path:
    """Write records as a legacy ``{infos, metadata}`` pkl (atomic, pickle protocol 4).

    Paths are stored relative to the pkl's folder and ``metadata['path_base'] = 'pkl_dir'`` is set so
    ``load_infos`` resolves them against that folder (or ``data_root``). Matrices are numpy arrays.
    """
    target = as_path(path)
    if not all(isinstance(r, SampleRecord) for r in records):
        raise TypeError(f"{target}: records must be SampleRecord instances")
    meta = {"version": "hybridocc"} | dict(metadata or {}) | {PATH_BASE_KEY: PATH_BASE_PKL_DIR}
    payload = {"infos": [_legacy_info(r, target.parent) for r in records], "metadata": meta}
    blob = pickle.dumps(payload, protocol=4)
    return atomic_write(target, lambda fh: fh.write(blob))
