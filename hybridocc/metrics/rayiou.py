"""RayIoU: occupancy scored along LiDAR-like rays (SparseOcc, Liu et al., ECCV 2024), in plain PyTorch.

The protocol (read from ``MCG-NJU/SparseOcc`` ``loaders/ray_metrics.py``, ``lib/dvr/dvr.cu`` and
``loaders/ego_pose_dataset.py``; re-implemented here, device-agnostic, no compiled op):

- **Rays.** From each origin, one ray per (pitch, azimuth): azimuths 0, 1, ..., 359 degrees and the pitch
  set of :func:`lidar_pitch_angles` (39 angles, -45 deg to +12.5 deg), direction
  (cos p cos a, cos p sin a, sin p) in the grid frame: 14,040 rays per origin.
- **Origins.** The LiDAR positions of the frames of the same scene, moved into the current frame;
  only those with lo + 1 m < x < hi - 1 m and the same for y (Occ3D: |x|, |y| < 39 m) are kept, in
  the scene's frame order, and when more than 8 remain, 8 are taken at ``round(linspace(0, n - 1, 8))``
  (:func:`select_origins`, :func:`scene_ray_origins`). The current frame is one of the candidates, not
  necessarily one of the 8.
- **Traversal.** Exact voxel stepping (Amanatides-Woo) from the voxel holding the origin, until the
  ray leaves the grid; there is no range limit besides the grid. On exact ties between the crossing
  distances, z steps before y and y before x. A ray whose origin is outside the grid starts where it
  enters the grid (distances are still measured from the origin).
- **Hit.** Each volume is binarised (occupied = label != free, ignore included); a ray's hit is the
  first occupied voxel it passes, the origin's own voxel included. Its **depth is the distance at
  which the ray leaves that voxel** (not where it enters), its class the label there. A ray that
  passes no occupied voxel has the class "free".
- **Scoring.** Only rays whose ground truth hits something are scored (a ground-truth ray that leaves
  the grid unhit is dropped; so is one whose ground-truth hit is an ignore voxel, a rule chosen here:
  Occ3D has no ignore label). Per class c, over all scored rays of all samples:
  ``G_c`` = rays with ground-truth class c, ``P_c`` = rays with predicted class c (a predicted miss is
  class free, so it is a false negative only), ``TP_c(k)`` = rays with both classes c and
  ``|depth_pred - depth_gt| < k`` metres. ``IoU_c(k) = TP_c(k) / (G_c + P_c - TP_c(k))`` for every class
  but free; ``rayiou@k`` = nanmean over classes, ``rayiou`` = nanmean over classes and the thresholds
  k = 1, 2, 4 (the same as the mean of the three, since an undefined class is undefined at every k).
  No camera mask is applied.

Counts are int64, summed over updates, merged exactly and summed over DDP ranks like the other metrics.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from hybridocc.metrics._base import as_long_tensor, check_same_shape, check_state, reduce_sum_, safe_ratio

ArrayLike = Tensor | np.ndarray

OCC3D_CLASS_NAMES = (
    "others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
    "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade",
    "vegetation", "free",
)
"""Occ3D-nuScenes labels in the file's own indices (17 = free)."""
RAYIOU_THRESHOLDS = (1.0, 2.0, 4.0)
"""Depth tolerances (metres) of rayiou@1, @2, @4."""
ORIGIN_MARGIN = 1.0
"""Origins closer than this (metres, in x or y) to the grid's side faces are not used (Occ3D: |x|, |y| < 39)."""
MAX_ORIGINS = 8
"""At most this many origins per sample."""
NUSCENES_LIDAR_IN_EGO = (0.9858, 0.0, 1.8402)
"""LIDAR_TOP position in the nuScenes ego frame (metres): the current-frame origin of SparseOcc's RayIoU,
used for ego-frame records that carry no LiDAR calibration (the Occ3D release's annotations.json)."""


# ------------------------------------------------------------------------------------------ rays
def lidar_pitch_angles() -> Tensor:
    """(39,) float64 pitch angles in radians, ascending: ``atan(k) - pi/2`` for k = 1..10 (-45 deg ..
    -5.7 deg), then continued with the last spacing (atan 10 - atan 9) while below 0.21 rad (the upper
    edge of the nuScenes LiDAR's field of view), the first angle at or above it included."""
    angles = [math.atan(k + 1) - math.pi / 2 for k in range(10)]
    while angles[-1] < 0.21:
        angles.append(angles[-1] + (angles[-1] - angles[-2]))
    return torch.tensor(angles, dtype=torch.float64)


def lidar_ray_directions(pitch: Tensor | None = None, azimuth_step_deg: float = 1.0) -> Tensor:
    """(P * A, 3) float64 unit directions, pitch-major: row ``i * A + j`` has pitch[i] and azimuth
    ``j * azimuth_step_deg`` degrees (A = 360 / step). pitch: (P,) radians, default :func:`lidar_pitch_angles`."""
    if not 0 < float(azimuth_step_deg) <= 360:
        raise ValueError(f"azimuth_step_deg: expected a step in (0, 360] degrees, got {azimuth_step_deg}")
    p = lidar_pitch_angles() if pitch is None else torch.as_tensor(pitch, dtype=torch.float64).reshape(-1)
    if p.numel() == 0 or not bool(torch.isfinite(p).all()):
        raise ValueError("pitch: expected a non-empty 1-D set of finite angles in radians")
    az = torch.deg2rad(torch.arange(0.0, 360.0, float(azimuth_step_deg), dtype=torch.float64))
    pp, aa = torch.meshgrid(p, az, indexing="ij")
    d = torch.stack([torch.cos(pp) * torch.cos(aa), torch.cos(pp) * torch.sin(aa), torch.sin(pp)], -1)
    return d.reshape(-1, 3)


def _grid_params(grid) -> tuple[tuple[float, ...], tuple[float, ...], tuple[int, ...]]:
    try:
        lo = tuple(float(v) for v in grid.lo)
        hi = tuple(float(v) for v in grid.hi)
        shape = tuple(int(v) for v in grid.shape)
    except (AttributeError, TypeError, ValueError):
        raise ValueError(f"grid: expected an object with lo, hi (3 floats) and shape (3 ints), got {grid!r}") from None
    if len(lo) != 3 or len(hi) != 3 or len(shape) != 3 or any(h <= l for l, h in zip(lo, hi)) or min(shape) < 1:
        raise ValueError(f"grid: expected 3-D lo < hi and a positive shape, got lo={lo} hi={hi} shape={shape}")
    return lo, hi, shape


def cast_rays(code: Tensor, grid, origins: Tensor, dirs: Tensor, volume: Tensor | None = None,
              num_bits: int = 2) -> tuple[Tensor, Tensor]:
    """First occupied voxel along each ray, for up to 8 occupancy volumes at once (one bit each).

    code: (B, X, Y, Z) uint8, bit k set where volume k is occupied; grid: lo, hi, shape (shape = (X, Y, Z));
    origins: (M, 3) metres in the grid frame; dirs: (M, 3) unit directions; volume: (M,) int64 sample
    of each ray in [0, B) (default all 0). Returns ``voxel`` (num_bits, M) int64, the hit voxel's flat
    index in its sample's (X, Y, Z) volume (C order), -1 = no hit, and ``depth`` (num_bits, M) float64,
    the distance from the origin at which the ray leaves that voxel (NaN = no hit).

    Vectorised over rays; the Python loop runs over traversal steps (at most X + Y + Z), and rays that
    are done (every volume hit, or out of the grid) are dropped as they finish.
    """
    lo, hi, shape = _grid_params(grid)
    if code.dim() != 4 or tuple(code.shape[1:]) != shape:
        raise ValueError(f"code: expected (B, {shape[0]}, {shape[1]}, {shape[2]}), got {tuple(code.shape)}")
    if not 1 <= int(num_bits) <= 8:
        raise ValueError(f"num_bits: expected 1..8 occupancy bits, got {num_bits}")
    dev = code.device
    o = origins.to(dev, torch.float64).reshape(-1, 3)
    d = dirs.to(dev, torch.float64).reshape(-1, 3)
    m = o.shape[0]
    if d.shape[0] != m:
        raise ValueError(f"dirs: expected one direction per origin row ({m}), got {d.shape[0]}")
    vol = torch.zeros(m, dtype=torch.int64, device=dev) if volume is None else volume.to(dev, torch.int64).reshape(-1)
    nb = int(num_bits)
    voxel = torch.full((nb, m), -1, dtype=torch.int64, device=dev)
    depth = torch.full((nb, m), float("nan"), dtype=torch.float64, device=dev)
    if m == 0:
        return voxel, depth
    lo_t = torch.tensor(lo, dtype=torch.float64, device=dev)
    hi_t = torch.tensor(hi, dtype=torch.float64, device=dev)
    n_t = torch.tensor(shape, dtype=torch.int64, device=dev)
    size = (hi_t - lo_t) / n_t.double()

    # where each ray enters (>= 0) and leaves the grid box (slab test)
    flat_dir = d == 0
    inside_slab = (o >= lo_t) & (o < hi_t)
    ta = (lo_t - o) / d  # inf / NaN on axes the ray is parallel to: replaced below
    tb = (hi_t - o) / d
    big = torch.full_like(ta, math.inf)
    t_in = torch.where(flat_dir, torch.where(inside_slab, -big, big), torch.minimum(ta, tb))
    t_out = torch.where(flat_dir, torch.where(inside_slab, big, -big), torch.maximum(ta, tb))
    t0 = t_in.amax(1).clamp_min(0.0)
    t1 = t_out.amin(1)
    ray = torch.nonzero(t0 < t1).squeeze(1)
    if ray.numel() == 0:
        return voxel, depth
    o, d, t0, sample = o[ray], d[ray], t0[ray], vol[ray]
    start = o + t0[:, None] * d
    idx = torch.floor((start - lo_t) / size).long()
    idx = torch.minimum(idx.clamp_min(0), n_t - 1)
    step = torch.where(d >= 0, 1, -1)
    boundary = lo_t + (idx + (step > 0).long()).double() * size
    moving = d != 0
    tmax = torch.where(moving, (boundary - o) / torch.where(moving, d, 1.0), math.inf)
    tdelta = torch.where(moving, size / d.abs().clamp_min(1e-300), math.inf)
    # columns in z, y, x order: argmin returns the first minimum, so ties step z, then y, then x
    rev = [2, 1, 0]
    idx, step, tmax, tdelta = idx[:, rev], step[:, rev], tmax[:, rev].contiguous(), tdelta[:, rev].contiguous()
    strides = torch.tensor([1, shape[2], shape[1] * shape[2]], dtype=torch.int64, device=dev)
    nvox = shape[0] * shape[1] * shape[2]
    pos = sample * nvox + (idx * strides).sum(1)  # flat index into code.reshape(-1)
    dpos = (step * strides).contiguous()  # change of pos per step along each axis
    rem = torch.where(step > 0, n_t[rev] - 1 - idx, idx).contiguous()  # steps left inside along each axis
    flat_code = code.reshape(-1)
    last = flat_code.numel() - 1
    full = (1 << nb) - 1
    done = torch.zeros(ray.shape[0], dtype=torch.uint8, device=dev)
    for _ in range(sum(shape) + 1):
        here = flat_code[pos.clamp(0, last)] & full
        new = here & ~done
        axis = tmax.argmin(1, keepdim=True)
        t_exit = tmax.gather(1, axis).squeeze(1)
        got = torch.nonzero(new).squeeze(1)
        if got.numel():
            bits = new[got]
            for k in range(nb):
                sel = got[(bits >> k) & 1 == 1]
                voxel[k, ray[sel]] = pos[sel]
                depth[k, ray[sel]] = t_exit[sel]
        done |= here
        pos += dpos.gather(1, axis).squeeze(1)
        tmax.scatter_add_(1, axis, tdelta.gather(1, axis))
        left = rem.gather(1, axis) - 1
        rem.scatter_(1, axis, left)
        alive = (left.squeeze(1) >= 0) & (done != full)
        n_alive = int(alive.sum())
        if n_alive == 0:
            break
        if n_alive < 0.75 * alive.numel():  # drop finished rays
            keep = torch.nonzero(alive).squeeze(1)
            ray, pos, dpos, tmax, tdelta, rem, done = (
                ray[keep], pos[keep], dpos[keep], tmax[keep], tdelta[keep], rem[keep], done[keep])
        else:  # finished rays stay for now but record nothing more (pos is clamped when read)
            done = torch.where(alive, done, full)
    voxel = torch.where(voxel >= 0, voxel - vol[None] * nvox, voxel)
    return voxel, depth


# --------------------------------------------------------------------------------------- origins
def select_origins(positions: ArrayLike, grid, margin: float = ORIGIN_MARGIN, max_origins: int = MAX_ORIGINS) -> Tensor:
    """The origins RayIoU casts from, chosen among candidate sensor positions.

    positions: (F, 3) metres in the grid frame, in the scene's frame order. Keeps those strictly inside
    the grid's x and y range shrunk by ``margin`` on each side (z is not checked), then, if more than
    ``max_origins`` remain, the ones at ``round(linspace(0, n - 1, max_origins))`` (numpy rounding).
    Returns (T, 3) float64, T <= max_origins, possibly 0.
    """
    lo, hi, _ = _grid_params(grid)
    p = np.asarray(positions.detach().cpu() if isinstance(positions, Tensor) else positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"positions: expected (F, 3) metres, got shape {p.shape}")
    if int(max_origins) < 1:
        raise ValueError(f"max_origins: expected >= 1, got {max_origins}")
    ok = np.ones(len(p), dtype=bool)
    for a in (0, 1):
        ok &= (p[:, a] > lo[a] + margin) & (p[:, a] < hi[a] - margin)
    p = p[ok]
    if len(p) > int(max_origins):
        p = p[np.round(np.linspace(0, len(p) - 1, int(max_origins))).astype(np.int64)]
    return torch.from_numpy(np.ascontiguousarray(p))


def _current_lidar(rec, grid_frame: str) -> np.ndarray:
    """(4, 4) LiDAR -> grid frame of a record's own frame."""
    if grid_frame != "ego":
        return np.eye(4)
    l2e = getattr(rec, "lidar2ego", None)
    out = np.eye(4) if l2e is None else np.asarray(l2e, dtype=np.float64).copy()
    if not getattr(rec, "lidar_path", "") and np.allclose(out, np.eye(4)):  # no LiDAR calibration in the index
        out[:3, 3] = NUSCENES_LIDAR_IN_EGO
    return out


def scene_ray_origins(records: Sequence[Any], grid, grid_frame: str = "ego", margin: float = ORIGIN_MARGIN,
                      max_origins: int = MAX_ORIGINS) -> tuple[dict[str, Tensor], str]:
    """RayIoU origins per sample token from dataset records -> ({token: (T, 3) float64}, description).

    records: objects with ``token``, ``timestamp``, ``lidar2ego`` (4, 4) and optionally ``scene`` (str) and
    ``ego2global`` (4, 4) (:class:`hybridocc.data.formats.SampleRecord`); grid_frame: "ego" (Occ3D) or
    "lidar" (the grid frame is the sample's LiDAR frame). Where every frame of a scene has an ego pose,
    each sample's candidates are the LiDAR positions of all frames of its scene (ordered by timestamp)
    in its own grid frame, chosen by :func:`select_origins`; otherwise (or when none is kept) the
    current frame's LiDAR position. Records without LiDAR calibration in an ego-frame grid use
    :data:`NUSCENES_LIDAR_IN_EGO`. description: "scene ego poses", "current frame", or a mix with counts.
    """
    if grid_frame not in ("ego", "lidar"):
        raise ValueError(f"grid_frame: expected 'ego' or 'lidar', got {grid_frame!r}")
    scenes: dict[str, list[Any]] = {}
    for rec in records:
        scene = str(getattr(rec, "scene", "") or "")
        if scene and getattr(rec, "ego2global", None) is not None:
            scenes.setdefault(scene, []).append(rec)
    out: dict[str, Tensor] = {}
    from_scene = 0
    for frames in scenes.values():
        frames = sorted(frames, key=lambda r: float(getattr(r, "timestamp", 0.0)))
        lidar2global = np.stack([np.asarray(r.ego2global, dtype=np.float64) @ _current_lidar(r, "ego") for r in frames])
        centres = lidar2global[:, :, 3]  # (F, 4) homogeneous LiDAR positions in the global frame
        for ref in frames:
            grid2global = np.asarray(ref.ego2global, dtype=np.float64)
            if grid_frame == "lidar":
                grid2global = grid2global @ _current_lidar(ref, "ego")
            pos = (np.linalg.inv(grid2global) @ centres.T).T[:, :3]
            chosen = select_origins(pos, grid, margin, max_origins)
            if len(chosen):
                out[str(ref.token)] = chosen
                from_scene += 1
    total = 0
    for rec in records:
        total += 1
        if str(rec.token) not in out:
            out[str(rec.token)] = torch.from_numpy(_current_lidar(rec, grid_frame)[:3, 3].copy())[None]
    if from_scene == total:
        return out, "scene ego poses"
    if from_scene == 0:
        return out, "current frame"
    return out, f"scene ego poses ({from_scene} of {total} samples; current frame for the rest)"


def current_frame_origin(grid_frame: str) -> Tensor:
    """(1, 3) float64 default current-frame origin without records: the LiDAR itself ("lidar" grids)
    or :data:`NUSCENES_LIDAR_IN_EGO` ("ego" grids)."""
    if grid_frame not in ("ego", "lidar"):
        raise ValueError(f"grid_frame: expected 'ego' or 'lidar', got {grid_frame!r}")
    xyz = NUSCENES_LIDAR_IN_EGO if grid_frame == "ego" else (0.0, 0.0, 0.0)
    return torch.tensor([xyz], dtype=torch.float64)


# ---------------------------------------------------------------------------------------- metric
class RayIoUMetric:
    """Accumulating RayIoU (module docstring): int64 ray counts per class, ratios taken in ``compute``.

    grid: lo, hi, shape of the label volumes (default the Occ3D grid [-40, -40, -1, 40, 40, 5.4],
    200 x 200 x 16); labels 0..num_classes-1 with ``free_index`` the free class (Occ3D 17; SurroundOcc /
    synthetic labels 0) and ``ignore_index`` (255) not a class; class_names: num_classes names (default
    Occ3D's when num_classes = 18, else the indices as strings); thresholds: depth tolerances in metres;
    pitch / azimuth_step_deg: the ray pattern (:func:`lidar_ray_directions`); max_rays: rays traversed
    at once, in whole origins and at least one (memory: a few hundred bytes per ray).

    ``compute()`` returns ``{"rayiou", "rayiou@1", "rayiou@2", "rayiou@4", "per_class"}``:
    floats (NaN when undefined, e.g. before any update), and per_class = {class name: {"rayiou@1",
    "rayiou@2", "rayiou@4"}} for every class but free. ``num_rays`` = rays scored so far.
    """

    _kind = "rayiou"

    def __init__(self, grid=None, num_classes: int = 18, free_index: int = 17, ignore_index: int = 255,
                 class_names: Sequence[str] | None = None, thresholds: Sequence[float] = RAYIOU_THRESHOLDS,
                 pitch: Tensor | None = None, azimuth_step_deg: float = 1.0, max_rays: int = 1 << 20) -> None:
        if grid is None:
            from hybridocc.geometry import OCC3D_GRID

            grid = OCC3D_GRID
        self.lo, self.hi, self.shape = _grid_params(grid)
        self.num_classes = int(num_classes)
        if self.num_classes < 2:
            raise ValueError(f"num_classes: expected >= 2, got {num_classes}")
        if not 0 <= int(free_index) < self.num_classes:
            raise ValueError(f"free_index: expected a class id in [0, {self.num_classes}), got {free_index}")
        self.free_index = int(free_index)
        self.ignore_index = int(ignore_index)
        if 0 <= self.ignore_index < self.num_classes:
            raise ValueError(f"ignore_index: {ignore_index} collides with a class id in [0, {self.num_classes})")
        if class_names is None:
            class_names = OCC3D_CLASS_NAMES if self.num_classes == len(OCC3D_CLASS_NAMES) else [
                str(i) for i in range(self.num_classes)]
        self.class_names = tuple(str(n) for n in class_names)
        if len(self.class_names) != self.num_classes or len(set(self.class_names)) != self.num_classes:
            raise ValueError(f"class_names: expected {self.num_classes} distinct names, got {list(self.class_names)}")
        self.thresholds = tuple(float(t) for t in thresholds)
        if not self.thresholds or any(not (t > 0 and math.isfinite(t)) for t in self.thresholds):
            raise ValueError(f"thresholds: expected positive finite depth tolerances in metres, got {thresholds}")
        if int(max_rays) < 1:
            raise ValueError(f"max_rays: expected >= 1, got {max_rays}")
        self.max_rays = int(max_rays)
        self.dirs = lidar_ray_directions(pitch, azimuth_step_deg)
        """(R, 3) float64 ray directions cast from every origin."""
        c, j = self.num_classes, len(self.thresholds)
        self.gt_count = torch.zeros(c, dtype=torch.int64)
        self.pred_count = torch.zeros(c, dtype=torch.int64)
        self.tp_count = torch.zeros(j, c, dtype=torch.int64)

    @property
    def grid(self):
        from hybridocc.geometry import VoxelGrid

        return VoxelGrid(self.lo, self.hi, self.shape)

    @property
    def num_rays(self) -> int:
        """Rays scored so far (ground truth hits a class)."""
        return int(self.gt_count.sum())

    # ------------------------------------------------------------------------------- accumulate
    def _origins(self, origins: ArrayLike | Sequence[ArrayLike], batch: int) -> list[Tensor]:
        if isinstance(origins, (Tensor, np.ndarray)):
            o = torch.as_tensor(origins)
            if o.dim() == 2:
                rows = [o] * batch
            elif o.dim() == 3 and o.shape[0] == batch:
                rows = list(o)
            else:
                raise ValueError(f"origins: expected (T, 3), ({batch}, T, 3) or a list of {batch} (T_b, 3) "
                                 f"arrays (metres, grid frame), got shape {tuple(o.shape)}")
        elif isinstance(origins, Sequence) and not isinstance(origins, (str, bytes)):
            if len(origins) != batch:
                raise ValueError(f"origins: expected one (T_b, 3) array per sample ({batch}), got {len(origins)}")
            rows = [torch.as_tensor(o) for o in origins]
        else:
            raise ValueError(f"origins: expected a tensor, array or list of (T_b, 3) arrays, got {type(origins).__name__}")
        out = []
        for b, o in enumerate(rows):
            if o.is_complex() or o.dim() != 2 or o.shape[1] != 3 or o.shape[0] == 0:
                raise ValueError(f"origins of sample {b}: expected (T, 3) with T >= 1 (metres, grid frame), "
                                 f"got shape {tuple(o.shape)}")
            o = o.double()
            if not bool(torch.isfinite(o).all()):
                raise ValueError(f"origins of sample {b}: expected finite coordinates")
            out.append(o)
        return out

    def update(self, pred: ArrayLike, target: ArrayLike, origins: ArrayLike | Sequence[ArrayLike]) -> None:
        """Add a batch. pred, target: (B, X, Y, Z) or (X, Y, Z) integer labels on the metric's grid (pred in
        [0, C), target in [0, C) or ignore); origins: (T, 3) for every sample, (B, T, 3), or a list of B
        (T_b, 3) arrays: ray origins in metres in the grid frame."""
        p = as_long_tensor(pred, "pred")
        t = as_long_tensor(target, "target").to(p.device)
        check_same_shape(p, t, "pred", "target")
        if p.dim() == 3:
            p, t = p[None], t[None]
        if p.dim() != 4 or tuple(p.shape[1:]) != self.shape:
            raise ValueError(f"pred: expected (B, {', '.join(map(str, self.shape))}) or ({', '.join(map(str, self.shape))}) "
                             f"labels on the metric's grid, got shape {tuple(pred.shape)}")
        c = self.num_classes
        if p.numel() and bool(((p < 0) | (p >= c)).any()):
            bad = p[(p < 0) | (p >= c)][0].item()
            raise ValueError(f"pred holds label {bad}; expected classes in [0, {c})")
        bad_t = ((t < 0) | (t >= c)) & (t != self.ignore_index)
        if t.numel() and bool(bad_t.any()):
            raise ValueError(f"target holds label {t[bad_t][0].item()}; expected classes in [0, {c}) or ignore "
                             f"{self.ignore_index}")
        batch = p.shape[0]
        rows = self._origins(origins, batch)
        dev = p.device
        code = ((p != self.free_index).to(torch.uint8) | ((t != self.free_index).to(torch.uint8) << 1))
        dirs = self.dirs.to(dev)
        r = dirs.shape[0]
        vox = self.shape[0] * self.shape[1] * self.shape[2]
        # one row per (sample, origin); rays of a row are its origin x every direction
        org = torch.cat(rows).to(dev)
        row_sample = torch.cat([torch.full((len(o),), b, dtype=torch.int64) for b, o in enumerate(rows)]).to(dev)
        per_chunk = max(1, self.max_rays // r)
        p_flat, t_flat = p.reshape(-1), t.reshape(-1)
        gt_cnt = torch.zeros(c, dtype=torch.int64, device=dev)
        pred_cnt = torch.zeros_like(gt_cnt)
        tp = torch.zeros(len(self.thresholds), c, dtype=torch.int64, device=dev)
        for s in range(0, org.shape[0], per_chunk):
            o = org[s:s + per_chunk]
            sample = row_sample[s:s + per_chunk].repeat_interleave(r)
            voxel, depth = cast_rays(code, self, o.repeat_interleave(r, 0), dirs.repeat(len(o), 1), sample)
            base = sample * vox
            gt_hit = voxel[1] >= 0
            gt_label = torch.where(gt_hit, t_flat[base + voxel[1].clamp_min(0)], self.free_index)
            scored = gt_hit & (gt_label != self.ignore_index)
            pred_label = torch.where(voxel[0] >= 0, p_flat[base + voxel[0].clamp_min(0)], self.free_index)
            gl, pl = gt_label[scored], pred_label[scored]
            err = (depth[0] - depth[1]).abs()[scored]  # NaN where the prediction has no hit (class free)
            gt_cnt += torch.bincount(gl, minlength=c)
            pred_cnt += torch.bincount(pl, minlength=c)
            same = gl == pl
            for j, thr in enumerate(self.thresholds):
                tp[j] += torch.bincount(gl[same & (err < thr)], minlength=c)
        self.gt_count += gt_cnt.cpu()
        self.pred_count += pred_cnt.cpu()
        self.tp_count += tp.cpu()

    def reset(self) -> None:
        self.gt_count.zero_()
        self.pred_count.zero_()
        self.tp_count.zero_()

    def merge(self, other: "RayIoUMetric") -> "RayIoUMetric":
        """Add the counts of another RayIoUMetric with the same settings (in place); returns self."""
        if type(other) is not type(self) or other._fields() != self._fields():
            raise ValueError(f"cannot merge {type(other).__name__} with settings "
                             f"{getattr(other, '_fields', dict)()} into RayIoUMetric {self._fields()}")
        self.gt_count += other.gt_count
        self.pred_count += other.pred_count
        self.tp_count += other.tp_count
        return self

    def all_reduce(self) -> "RayIoUMetric":
        """Sum the counts over torch.distributed ranks (no-op if not initialised); returns self."""
        for t in (self.gt_count, self.pred_count, self.tp_count):
            reduce_sum_(t)
        return self

    # ------------------------------------------------------------------------------------ state
    def _fields(self) -> dict[str, Any]:
        return {"grid": [list(self.lo), list(self.hi), list(self.shape)], "num_classes": self.num_classes,
                "free_index": self.free_index, "ignore_index": self.ignore_index,
                "thresholds": list(self.thresholds), "rays_per_origin": int(self.dirs.shape[0])}

    def state(self) -> dict[str, Any]:
        """Plain dict (picklable, torch.save-able) holding a copy of the counts."""
        return {"kind": self._kind, **self._fields(), "gt_count": self.gt_count.clone(),
                "pred_count": self.pred_count.clone(), "tp_count": self.tp_count.clone()}

    def load_state(self, state: dict[str, Any]) -> None:
        """Replace the counts by those of ``state()`` from a metric with the same settings."""
        check_state(state, self._kind, self._fields())
        for key in ("gt_count", "pred_count", "tp_count"):
            want = getattr(self, key)
            got = torch.as_tensor(state[key], dtype=torch.int64)
            if got.shape != want.shape:
                raise ValueError(f"load_state: {key} has shape {tuple(got.shape)}, expected {tuple(want.shape)}")
            setattr(self, key, got.clone())

    # ---------------------------------------------------------------------------------- results
    def class_iou(self) -> Tensor:
        """(J, C) float64 IoU per threshold and class (free included; NaN where G + P - TP = 0)."""
        return safe_ratio(self.tp_count, (self.gt_count + self.pred_count)[None] - self.tp_count)

    def compute(self) -> dict[str, Any]:
        keep = [i for i in range(self.num_classes) if i != self.free_index]
        iou = self.class_iou()[:, keep]
        names = [f"rayiou@{t:g}" for t in self.thresholds]

        def nanmean(x: Tensor) -> float:
            x = x[~torch.isnan(x)]
            return float(x.mean()) if x.numel() else float("nan")

        out: dict[str, Any] = {"rayiou": nanmean(iou.reshape(-1))}
        for j, name in enumerate(names):
            out[name] = nanmean(iou[j])
        out["per_class"] = {self.class_names[c]: {name: float(iou[j, i]) for j, name in enumerate(names)}
                            for i, c in enumerate(keep)}
        return out
