"""Analytic ray casting against a Scene: ray-plane / ray-box / ray-cylinder / ray-sphere intersection
and a z-buffer over ray images (camera pixels, LiDAR beams x azimuths).

Rays come as a ``RayImage``: one origin and unit directions (H, W, 3), so ``t`` is the Euclidean
distance. Every primitive is tested only against the rays inside a conservative rectangle of the
ray image (from its bounding box), so the work scales with the primitives' image area instead of
(#rays x #primitives); ``cast_reference`` tests every ray against every primitive and must give the
same result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hybridocc.synth.scene import BOX, CYLINDER, SPHERE, Primitives, Scene

HIT_NONE, HIT_GROUND, HIT_PRIM = 0, 1, 2
NEAR = 0.05
"""Rays start this far from the origin (metres)."""


# ---------------------------------------------------------------------------------- intersections
def ray_ground(origin: np.ndarray, dirs: np.ndarray, ground_z: float) -> np.ndarray:
    """Distance to the plane z = ground_z along dirs (..., 3) from origin (3,); inf if none (> NEAR)."""
    dz = dirs[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ground_z - origin[2]) / dz
    return np.where((dz < 0) & (t > NEAR), t, np.inf)


def ray_box(origin: np.ndarray, dirs: np.ndarray, center: np.ndarray, half: np.ndarray, yaw: float) -> np.ndarray:
    """Entry distance into a yaw-rotated box (slab method); inf if missed. dirs (M, 3) -> (M,)."""
    c, s = math.cos(yaw), math.sin(yaw)
    p = origin - center
    o = np.array([c * p[0] + s * p[1], -s * p[0] + c * p[1], p[2]])
    d = (c * dirs[:, 0] + s * dirs[:, 1], -s * dirs[:, 0] + c * dirs[:, 1], dirs[:, 2])
    tmin = np.full(len(dirs), -np.inf)
    tmax = np.full(len(dirs), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for a in range(3):
            inv = 1.0 / d[a]
            t1 = (-half[a] - o[a]) * inv
            t2 = (half[a] - o[a]) * inv
            np.maximum(tmin, np.minimum(t1, t2), out=tmin)
            np.minimum(tmax, np.maximum(t1, t2), out=tmax)
    hit = (tmax >= tmin) & (tmin > NEAR)
    return np.where(hit, tmin, np.inf)


def ray_cylinder(origin: np.ndarray, dirs: np.ndarray, center: np.ndarray, radius: float, half_h: float) -> np.ndarray:
    """Entry distance into a vertical finite cylinder (side or caps); inf if missed. (M, 3) -> (M,)."""
    ox, oy, oz = origin[0] - center[0], origin[1] - center[1], origin[2] - center[2]
    dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    cc = ox * ox + oy * oy - radius * radius
    disc = b * b - a * cc
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    z_side = oz + t_side * dz
    side_ok = (disc >= 0) & (a > 1e-12) & (np.abs(z_side) <= half_h) & (t_side > NEAR)
    t = np.where(side_ok, t_side, np.inf)
    for zc in (half_h, -half_h):
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = (zc - oz) / dz
            px, py = ox + tc * dx, oy + tc * dy
            ok = (tc > NEAR) & (px * px + py * py <= radius * radius)
        t = np.where(ok & (tc < t), tc, t)
    return t


def ray_sphere(origin: np.ndarray, dirs: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """Entry distance into a sphere along unit dirs (M, 3); inf if missed."""
    oc = origin - center
    b = dirs[:, 0] * oc[0] + dirs[:, 1] * oc[1] + dirs[:, 2] * oc[2]
    cc = float(oc @ oc) - radius * radius
    disc = b * b - cc
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc >= 0) & (t > NEAR), t, np.inf)


def ray_primitive(prims: Primitives, i: int, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Entry distance of unit rays dirs (M, 3) into primitive i; inf where missed."""
    k = int(prims.kind[i])
    if k == BOX:
        return ray_box(origin, dirs, prims.center[i], prims.size[i], float(prims.yaw[i]))
    if k == CYLINDER:
        return ray_cylinder(origin, dirs, prims.center[i], float(prims.size[i, 0]), float(prims.size[i, 2]))
    if k == SPHERE:
        return ray_sphere(origin, dirs, prims.center[i], float(prims.size[i, 0]))
    raise ValueError(f"primitive {i}: unknown kind {k}")


def primitive_normals(prims: Primitives, index: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Outward unit normals at surface points (M, 3) of primitives index (M,) -> (M, 3)."""
    n = np.zeros_like(points)
    c = prims.center[index]
    p = points - c
    kind = prims.kind[index]
    sz = prims.size[index]
    # boxes: the local axis whose face is nearest
    m = kind == BOX
    if m.any():
        yaw = prims.yaw[index[m]]
        cy, sy = np.cos(yaw), np.sin(yaw)
        pm, sm = p[m], sz[m]
        lx, ly, lz = cy * pm[:, 0] + sy * pm[:, 1], -sy * pm[:, 0] + cy * pm[:, 1], pm[:, 2]
        gx, gy, gz = sm[:, 0] - np.abs(lx), sm[:, 1] - np.abs(ly), sm[:, 2] - np.abs(lz)
        ax = (gx <= gy) & (gx <= gz)
        ay = ~ax & (gy <= gz)
        az = ~ax & ~ay
        nx, ny, nz = ax * np.sign(lx), ay * np.sign(ly), az * np.sign(lz)
        n[m] = np.stack([cy * nx - sy * ny, sy * nx + cy * ny, nz], axis=1)
    m = kind == CYLINDER
    if m.any():
        pm, sm = p[m], sz[m]
        rho = np.hypot(pm[:, 0], pm[:, 1])
        cap = np.abs(sm[:, 2] - np.abs(pm[:, 2])) < np.abs(sm[:, 0] - rho)
        radial = np.stack([pm[:, 0], pm[:, 1], np.zeros(len(pm))], axis=1) / np.maximum(rho, 1e-9)[:, None]
        capn = np.zeros_like(pm)
        capn[:, 2] = np.sign(pm[:, 2])
        n[m] = np.where(cap[:, None], capn, radial)
    m = kind == SPHERE
    if m.any():
        n[m] = p[m] / np.maximum(np.linalg.norm(p[m], axis=1, keepdims=True), 1e-9)
    return n


# -------------------------------------------------------------------------------------- ray images
@dataclass
class RayImage:
    """origin (3,); dirs (H, W, 3) unit directions. Subclasses give conservative per-primitive rects."""

    origin: np.ndarray
    dirs: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.dirs.shape[0], self.dirs.shape[1]

    def rects(self, prims: Primitives) -> list[tuple[int, int, int, int, int]]:
        """(primitive, r0, r1, c0, c1): ray rows r0:r1, columns c0:c1 that may hit that primitive."""
        raise NotImplementedError


# the 12 edges of a box whose 8 corners are ordered by (x, y, z) bits (C order of [0, 1]^3)
_BOX_EDGES = tuple((a, a | bit) for bit in (1, 2, 4) for a in range(8) if not a & bit)


@dataclass
class PinholeRays(RayImage):
    """Rays through the pixel centres of one camera. lidar2img (4, 4) maps the scene frame to pixels."""

    lidar2img: np.ndarray | None = None

    @classmethod
    def from_lidar2img(cls, lidar2img: np.ndarray, image_hw: tuple[int, int]) -> "PinholeRays":
        h, w = image_hw
        m = np.asarray(lidar2img, dtype=np.float64)
        inv = np.linalg.inv(m)
        origin = inv[:3, 3] / inv[3, 3]
        v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
        pix = np.stack([u, v, np.ones_like(u)], axis=-1)  # (H, W, 3) = (u, v, 1) at depth 1
        d = pix @ inv[:3, :3].T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return cls(origin=origin, dirs=d, lidar2img=m)

    def rects(self, prims: Primitives) -> list[tuple[int, int, int, int, int]]:
        if len(prims) == 0:
            return []
        h, w = self.shape
        box = prims.aabb()  # (P, 2, 3)
        sel = np.array(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij")).reshape(3, -1).T  # (8, 3)
        corners = box[:, sel, [0, 1, 2]]  # (P, 8, 3)
        hom = np.concatenate([corners, np.ones(corners.shape[:-1] + (1,))], axis=-1)
        cam = hom @ self.lidar2img.T  # (P, 8, 4)
        depth = cam[..., 2]
        front = depth > NEAR
        lo = np.full((len(prims), 2), np.inf)
        hi = np.full((len(prims), 2), -np.inf)
        full = front.all(axis=1)
        if full.any():
            uv = cam[full, :, :2] / depth[full, :, None]
            lo[full], hi[full] = uv.min(axis=1), uv.max(axis=1)
        for i in np.flatnonzero(front.any(axis=1) & ~full):  # clip at the near plane
            pts = [cam[i, front[i]]]
            for a, b in _BOX_EDGES:
                da, db = depth[i, a], depth[i, b]
                if (da > NEAR) != (db > NEAR):
                    f = (NEAR - da) / (db - da)
                    pts.append((cam[i, a] + f * (cam[i, b] - cam[i, a]))[None])
            q = np.concatenate(pts)
            uv = q[:, :2] / q[:, 2:3]
            lo[i], hi[i] = uv.min(axis=0), uv.max(axis=0)
        with np.errstate(invalid="ignore"):
            c0 = np.clip(np.floor(lo[:, 0] - 0.5), 0, w)
            c1 = np.clip(np.ceil(hi[:, 0] + 0.5) + 1, 0, w)
            r0 = np.clip(np.floor(lo[:, 1] - 0.5), 0, h)
            r1 = np.clip(np.ceil(hi[:, 1] + 0.5) + 1, 0, h)
        ok = front.any(axis=1) & (c1 > c0) & (r1 > r0)
        return [(int(i), int(r0[i]), int(r1[i]), int(c0[i]), int(c1[i])) for i in np.flatnonzero(ok)]


@dataclass
class SpinningRays(RayImage):
    """A spinning LiDAR: rows = beams (elevations ascending, degrees), columns = azimuths
    phi_j = 2 pi j / A from +x towards +y."""

    elevations_deg: np.ndarray | None = None

    @classmethod
    def create(cls, origin, elevations_deg, num_azimuths: int) -> "SpinningRays":
        el = np.radians(np.asarray(elevations_deg, dtype=np.float64))
        if np.any(np.diff(el) <= 0):
            raise ValueError("LiDAR elevations must be strictly ascending")
        az = 2 * math.pi * np.arange(num_azimuths) / num_azimuths
        e, a = np.meshgrid(el, az, indexing="ij")
        d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)
        return cls(origin=np.asarray(origin, dtype=np.float64), dirs=d,
                   elevations_deg=np.asarray(elevations_deg, dtype=np.float64))

    def rects(self, prims: Primitives) -> list[tuple[int, int, int, int, int]]:
        if len(prims) == 0:
            return []
        h, w = self.shape
        ext = prims.half_extents()
        rel = prims.center - self.origin
        radius = np.linalg.norm(ext, axis=1)
        dist = np.linalg.norm(rel, axis=1)
        rho = np.hypot(rel[:, 0], rel[:, 1])
        el = np.radians(self.elevations_deg)
        out = []
        for i in range(len(prims)):
            if dist[i] <= radius[i] + 1e-6:
                out.append((i, 0, h, 0, w))
                continue
            ec = math.asin(rel[i, 2] / dist[i])
            ea = math.asin(radius[i] / dist[i])
            r0 = int(np.searchsorted(el, ec - ea, side="left"))
            r1 = int(np.searchsorted(el, ec + ea, side="right"))
            if r1 <= r0:
                continue
            if rho[i] <= radius[i]:
                out.append((i, r0, r1, 0, w))
                continue
            ac = math.atan2(rel[i, 1], rel[i, 0])
            aa = math.asin(radius[i] / rho[i])
            step = 2 * math.pi / w
            j0 = int(math.floor((ac - aa) / step))
            j1 = int(math.ceil((ac + aa) / step)) + 1
            if j1 - j0 >= w:
                out.append((i, r0, r1, 0, w))
                continue
            j0m = j0 % w
            j1m = j0m + (j1 - j0)
            if j1m <= w:
                out.append((i, r0, r1, j0m, j1m))
            else:
                out.append((i, r0, r1, j0m, w))
                out.append((i, r0, r1, 0, j1m - w))
        return out


# ----------------------------------------------------------------------------------------- casting
@dataclass
class Hits:
    """Per ray: t (H, W) distance (inf = miss), what (H, W) int8 HIT_*, prim (H, W) int32 (-1 unless
    HIT_PRIM), points (H, W, 3) hit positions (nan where missed)."""

    t: np.ndarray
    what: np.ndarray
    prim: np.ndarray
    points: np.ndarray


def _finish(rays: RayImage, scene: Scene, t_prim: np.ndarray, prim: np.ndarray, max_t: float) -> Hits:
    t_ground = ray_ground(rays.origin, rays.dirs, scene.ground_z)
    use_prim = t_prim <= t_ground
    t = np.where(use_prim, t_prim, t_ground)
    what = np.where(use_prim, HIT_PRIM, HIT_GROUND).astype(np.int8)
    miss = ~(np.isfinite(t) & (t <= max_t))
    what[miss] = HIT_NONE
    t = np.where(miss, np.inf, t)
    prim = np.where(what == HIT_PRIM, prim, -1).astype(np.int32)
    with np.errstate(invalid="ignore"):
        pts = rays.origin + t[..., None] * rays.dirs
    pts[miss] = np.nan
    return Hits(t=t, what=what, prim=prim, points=pts)


def cast(rays: RayImage, scene: Scene, max_t: float = np.inf) -> Hits:
    """Nearest hit per ray (primitives and ground), via per-primitive rectangles of the ray image."""
    h, w = rays.shape
    t_best = np.full((h, w), np.inf)
    prim = np.full((h, w), -1, dtype=np.int32)
    prims = scene.prims
    for i, r0, r1, c0, c1 in rays.rects(prims):
        sub = rays.dirs[r0:r1, c0:c1].reshape(-1, 3)
        t = ray_primitive(prims, i, rays.origin, sub).reshape(r1 - r0, c1 - c0)
        view = t_best[r0:r1, c0:c1]
        closer = t < view
        if closer.any():
            view[closer] = t[closer]
            prim[r0:r1, c0:c1][closer] = i
    return _finish(rays, scene, t_best, prim, max_t)


def cast_reference(rays: RayImage, scene: Scene, max_t: float = np.inf) -> Hits:
    """Slow reference: every ray against every primitive, no culling."""
    h, w = rays.shape
    flat = rays.dirs.reshape(-1, 3)
    t_best = np.full(h * w, np.inf)
    prim = np.full(h * w, -1, dtype=np.int32)
    for i in range(len(scene.prims)):
        t = ray_primitive(scene.prims, i, rays.origin, flat)
        closer = t < t_best
        t_best[closer] = t[closer]
        prim[closer] = i
    return _finish(rays, scene, t_best.reshape(h, w), prim.reshape(h, w), max_t)
