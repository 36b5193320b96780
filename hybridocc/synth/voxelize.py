"""Ground-truth voxels and visibility masks of a Scene on a VoxelGrid.

Labels (SSC style, complete including occluded interiors): every voxel is sampled on an S x S x S
lattice of sub-points (offsets (i + 0.5) / S of the voxel). An object primitive claims the voxels
where at least one sub-point lies inside it (above the ground plane); where several primitives
claim a voxel the one with more inside sub-points wins, ties going to the class earlier in
CLASS_PRIORITY. The voxel layer containing the ground plane gets, where no object claimed it, the
majority ground class of its S x S sub-columns (ties to the ground class; building interiors, where
the layout's class is EMPTY, count as empty). Everything else is empty (0).

Masks: ``traverse`` walks rays through the grid voxel by voxel (exact 3D DDA, Amanatides & Woo),
marking each voxel the ray enters up to a distance and optionally stopping at (and including) the
first occupied voxel: camera masks stop at the first occupied GT voxel, LiDAR masks run to the
return point.
"""

from __future__ import annotations

import math

import numpy as np

from hybridocc.geometry import VoxelGrid
from hybridocc.synth.scene import CLASS_PRIORITY, EMPTY, GROUND_CLASSES, NUM_CLASSES, Scene

_VOTE_CLASSES = GROUND_CLASSES + (EMPTY,)
"""Ground-layer vote candidates; argmax ties go to the earlier (a ground class)."""


def _sub_offsets(samples: int) -> np.ndarray:
    """(S^3, 3) sub-point offsets from the voxel centre, in voxel units."""
    u = (np.arange(samples) + 0.5) / samples - 0.5
    return np.stack(np.meshgrid(u, u, u, indexing="ij"), axis=-1).reshape(-1, 3)


def _priority_order(scene: Scene) -> np.ndarray:
    rank = np.full(NUM_CLASSES, len(CLASS_PRIORITY), dtype=np.int64)
    rank[list(CLASS_PRIORITY)] = np.arange(len(CLASS_PRIORITY))
    return np.argsort(rank[scene.prims.cls], kind="stable")


def _ground_layer(scene: Scene, grid: VoxelGrid, samples: int) -> tuple[int, np.ndarray] | None:
    """(z index of the ground layer, (X, Y) majority ground class) or None if the ground is outside."""
    lo, size = np.asarray(grid.lo), np.asarray(grid.voxel_size)
    kz = int(math.floor((scene.ground_z - lo[2]) / size[2]))
    if not 0 <= kz < grid.shape[2]:
        return None
    nx, ny = grid.shape[0], grid.shape[1]
    u = (np.arange(samples) + 0.5) / samples
    xs = lo[0] + (np.arange(nx)[:, None] + u[None, :]).reshape(-1) * size[0]
    ys = lo[1] + (np.arange(ny)[:, None] + u[None, :]).reshape(-1) * size[1]
    xy = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)
    sub = scene.layout.ground_class(xy).reshape(nx, samples, ny, samples)
    counts = np.stack([(sub == c).sum(axis=(1, 3)) for c in _VOTE_CLASSES], axis=-1)
    return kz, np.asarray(_VOTE_CLASSES, dtype=np.uint8)[np.argmax(counts, axis=-1)]


def voxelize(scene: Scene, grid: VoxelGrid, samples: int = 4) -> np.ndarray:
    """Scene -> labels (X, Y, Z) uint8 (0 empty, class ids 1..16)."""
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    lo, size, shape = np.asarray(grid.lo), np.asarray(grid.voxel_size), np.asarray(grid.shape)
    labels = np.zeros(grid.shape, dtype=np.uint8)
    best = np.zeros(grid.shape, dtype=np.int32)
    offsets = _sub_offsets(samples) * size
    full = samples**3
    radius = 0.5 * float(np.linalg.norm(size))
    prims = scene.prims
    aabb = prims.aabb()
    g = scene.ground_z
    all_centres = grid.centers_numpy()
    for i in _priority_order(scene):
        bmin = aabb[i, 0].copy()
        bmin[2] = max(bmin[2], g)
        i0 = np.clip(np.floor((bmin - lo) / size).astype(np.int64), 0, shape)
        i1 = np.clip(np.floor((aabb[i, 1] - lo) / size).astype(np.int64) + 1, 0, shape)
        if np.any(i1 <= i0):
            continue
        sl = tuple(slice(int(a), int(b)) for a, b in zip(i0, i1))
        centres = all_centres[sl]
        # exact SDF of (primitive minus what lies below the ground): decide whole voxels at once
        d = np.maximum(prims.sdf(i, centres), g - centres[..., 2])
        count = np.where(d <= -radius, full, 0).astype(np.int32)
        maybe = np.abs(d) < radius
        if maybe.any():
            pts = centres[maybe][:, None, :] + offsets[None]
            inside = (prims.sdf(i, pts) < 0) & (pts[..., 2] >= g)
            count[maybe] = inside.sum(axis=1)
        region_best, region_lab = best[sl], labels[sl]
        win = count > region_best
        region_best[win] = count[win]
        region_lab[win] = prims.cls[i]
    ground = _ground_layer(scene, grid, samples)
    if ground is not None:
        kz, gcls = ground
        layer = labels[:, :, kz]
        free = layer == 0
        layer[free] = gcls[free]
    return labels


def voxelize_reference(scene: Scene, grid: VoxelGrid, samples: int = 4) -> np.ndarray:
    """Slow reference of ``voxelize``: every sub-point of every voxel against every primitive."""
    lo, size = np.asarray(grid.lo), np.asarray(grid.voxel_size)
    centres = grid.centers_numpy().reshape(-1, 3)
    pts = centres[:, None, :] + (_sub_offsets(samples) * size)[None]
    g = scene.ground_z
    best = np.zeros(len(centres), dtype=np.int64)
    labels = np.zeros(len(centres), dtype=np.uint8)
    for i in _priority_order(scene):
        count = ((scene.prims.sdf(i, pts) < 0) & (pts[..., 2] >= g)).sum(axis=1)
        win = count > best
        best[win] = count[win]
        labels[win] = scene.prims.cls[i]
    labels = labels.reshape(grid.shape)
    kz = int(math.floor((g - lo[2]) / size[2]))
    if 0 <= kz < grid.shape[2]:
        sub_xy = pts[:, :, :2].reshape(-1, samples, samples, samples, 2)[:, :, :, 0, :]  # one z level
        cls = scene.layout.ground_class(sub_xy.reshape(-1, 2)).reshape(-1, samples * samples)
        votes = np.stack([(cls == c).sum(axis=1) for c in _VOTE_CLASSES], axis=1)
        gcls = np.asarray(_VOTE_CLASSES, dtype=np.uint8)[np.argmax(votes, axis=1)].reshape(grid.shape)
        layer = labels[:, :, kz]
        free = layer == 0
        layer[free] = gcls[:, :, kz][free]
    return labels


# ------------------------------------------------------------------------------------- traversal
def _grid_span(grid: VoxelGrid, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances (R,) where each ray enters (>= 0) and leaves the grid box (enter > leave: misses)."""
    lo, hi = np.asarray(grid.lo), np.asarray(grid.hi)
    t0 = np.zeros(len(dirs))
    t1 = np.full(len(dirs), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for a in range(3):
            inv = 1.0 / dirs[:, a]
            ta = (lo[a] - origins[:, a]) * inv
            tb = (hi[a] - origins[:, a]) * inv
            inside = (origins[:, a] >= lo[a]) & (origins[:, a] < hi[a])
            flat = dirs[:, a] == 0  # parallel to the slab: always in it or never
            lo_t = np.where(flat, np.where(inside, -np.inf, np.inf), np.minimum(ta, tb))
            hi_t = np.where(flat, np.where(inside, np.inf, -np.inf), np.maximum(ta, tb))
            t0 = np.maximum(t0, lo_t)
            t1 = np.minimum(t1, hi_t)
    return t0, t1


def traverse(
    grid: VoxelGrid,
    origins: np.ndarray,
    dirs: np.ndarray,
    t_end: np.ndarray,
    stop_at: np.ndarray | None = None,
) -> np.ndarray:
    """Voxels entered by rays (exact DDA). origins (R, 3) or (3,), dirs (R, 3), t_end (R,) distances
    in units of |dir|; stop_at (X, Y, Z) bool: a ray stops after marking the first such voxel.
    Returns visited (X, Y, Z) bool."""
    dirs = np.asarray(dirs, dtype=np.float64)
    origins = np.broadcast_to(np.asarray(origins, dtype=np.float64), dirs.shape)
    t_end = np.broadcast_to(np.asarray(t_end, dtype=np.float64), dirs.shape[:1])
    lo, size, shape = np.asarray(grid.lo), np.asarray(grid.voxel_size), np.asarray(grid.shape)
    nx, ny, nz = grid.shape
    visited = np.zeros(grid.num_voxels, dtype=bool)
    stop_flat = None if stop_at is None else np.asarray(stop_at, dtype=bool).reshape(-1)
    t0, t1 = _grid_span(grid, origins, dirs)
    t_stop = np.minimum(t1, t_end)
    act = np.flatnonzero(t0 <= t_stop)
    if len(act) == 0:
        return visited.reshape(grid.shape)
    o, d, ts, tc = origins[act], dirs[act], t_stop[act], t0[act]
    p = o + tc[:, None] * d
    idx = np.clip(np.floor((p - lo) / size).astype(np.int64), 0, shape - 1)
    step = np.sign(d).astype(np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        boundary = lo + (idx + (step > 0)) * size
        tmax = np.where(d != 0, (boundary - o) / d, np.inf)
        tdelta = np.where(d != 0, size / np.abs(d), np.inf)
    # one contiguous 1-D array per axis: fancy indexing and small-axis reductions are slow in numpy
    ix, iy, iz = (np.ascontiguousarray(idx[:, a]) for a in range(3))
    tx, ty, tz = (np.ascontiguousarray(tmax[:, a]) for a in range(3))
    dx, dy, dz = (np.ascontiguousarray(tdelta[:, a]) for a in range(3))
    sx, sy, sz = (np.ascontiguousarray(step[:, a]) for a in range(3))
    while len(ix):
        flat = (ix * ny + iy) * nz + iz
        visited[flat] = True
        ax = (tx <= ty) & (tx <= tz)
        ay = ~ax & (ty <= tz)
        az = ~(ax | ay)
        t_next = np.where(ax, tx, np.where(ay, ty, tz))
        alive = t_next <= ts
        if stop_flat is not None:
            alive &= ~stop_flat[flat]
        ix = ix + sx * ax
        iy = iy + sy * ay
        iz = iz + sz * az
        tx = np.where(ax, tx + dx, tx)
        ty = np.where(ay, ty + dy, ty)
        tz = np.where(az, tz + dz, tz)
        alive &= (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & (iz >= 0) & (iz < nz)
        if not alive.all():
            k = np.flatnonzero(alive)
            ix, iy, iz, tx, ty, tz = ix[k], iy[k], iz[k], tx[k], ty[k], tz[k]
            dx, dy, dz, sx, sy, sz, ts = dx[k], dy[k], dz[k], sx[k], sy[k], sz[k], ts[k]
    return visited.reshape(grid.shape)


def traverse_reference(
    grid: VoxelGrid, origin: np.ndarray, direction: np.ndarray, t_end: float,
    stop_at: np.ndarray | None = None, step: float = 2e-4,
) -> set[tuple[int, int, int]]:
    """Slow reference for one ray: sample it every ``step`` metres, collect the voxels in order."""
    t0, t1 = _grid_span(grid, np.asarray(origin, float)[None], np.asarray(direction, float)[None])
    end = min(float(t1[0]), float(t_end))
    out: set[tuple[int, int, int]] = set()
    if t0[0] > end:
        return out
    ts = np.arange(float(t0[0]), end, step)
    pts = np.asarray(origin) + ts[:, None] * np.asarray(direction)
    lo, size = np.asarray(grid.lo), np.asarray(grid.voxel_size)
    idx = np.floor((pts - lo) / size).astype(np.int64)
    ok = ((idx >= 0) & (idx < np.asarray(grid.shape))).all(axis=1)
    idx = idx[ok]
    if len(idx) == 0:
        return out
    change = np.ones(len(idx), dtype=bool)
    change[1:] = (idx[1:] != idx[:-1]).any(axis=1)
    for v in map(tuple, idx[change].tolist()):
        out.add(v)
        if stop_at is not None and stop_at[v]:
            break
    return out
