"""Analytic description of a synthetic driving scene, in the LiDAR frame (x right, y forward, z up).

A scene is a flat ground plane ``z = ground_z`` whose class (road / sidewalk / terrain / other_flat)
is a closed-form function of (x, y) given by a few road strips (straight or circular arcs, with
crossings and T-junctions), plus a table of solid primitives (yaw-rotated boxes, vertical cylinders,
spheres), each with a nuScenes class id (anchors §1.1). The GT voxels (voxelize.py), the camera
images (render.py) and the LiDAR sweep (lidar.py) are all computed from this one description.

``generate_scene(rng, extent, ground_z)`` draws a scene: a main road through the ego position whose
heading, lateral offset, width and curvature vary, optional crossing / T-junction roads, buildings
along the roads with varying setbacks, gaps and heights, walls, hedges, street lamps, trees and
bushes, vehicles in lanes and parked, pedestrians on sidewalks and crossings, and construction
zones with barriers and traffic cones. Three district styles (urban, suburban, open) set densities.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# ---------------------------------------------------------------------------------------- classes
EMPTY = 0
BARRIER = 1
BICYCLE = 2
BUS = 3
CAR = 4
CONSTRUCTION_VEHICLE = 5
MOTORCYCLE = 6
PEDESTRIAN = 7
TRAFFIC_CONE = 8
TRAILER = 9
TRUCK = 10
DRIVEABLE_SURFACE = 11
OTHER_FLAT = 12
SIDEWALK = 13
TERRAIN = 14
MANMADE = 15
VEGETATION = 16
NUM_CLASSES = 17
CLASS_NAMES = (
    "empty", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
    "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain",
    "manmade", "vegetation",
)
GROUND_CLASSES = (DRIVEABLE_SURFACE, OTHER_FLAT, SIDEWALK, TERRAIN)
USED_CLASSES = (
    BARRIER, BICYCLE, BUS, CAR, MOTORCYCLE, PEDESTRIAN, TRAFFIC_CONE, TRAILER, TRUCK,
    DRIVEABLE_SURFACE, OTHER_FLAT, SIDEWALK, TERRAIN, MANMADE, VEGETATION,
)
"""Classes the generator produces (construction_vehicle never appears)."""

# Voxel ties between objects go to the class listed first (small, thin things win).
CLASS_PRIORITY = (PEDESTRIAN, TRAFFIC_CONE, BICYCLE, MOTORCYCLE, BARRIER, CAR, BUS, TRUCK, TRAILER,
                  CONSTRUCTION_VEHICLE, VEGETATION, MANMADE)

# ------------------------------------------------------------------------------------- primitives
BOX, CYLINDER, SPHERE = 0, 1, 2
TEXTURE_PLAIN, TEXTURE_WINDOWS, TEXTURE_LEAVES = 0, 1, 2


@dataclass
class Primitives:
    """P solid primitives. kind (P,) int8 BOX/CYLINDER/SPHERE; cls (P,) uint8 class id;
    center (P, 3) metres; size (P, 3): box half extents in its local frame (local x = yaw direction),
    cylinder (radius, radius, half height), sphere (radius, radius, radius); yaw (P,) radians about z
    (boxes only); shade (P,) colour multiplier; texture (P,) int8 TEXTURE_*; shell (P,) wall thickness
    in metres of a hollow, open-topped box (a building facade: the solid is the box minus the box shrunk
    by ``shell`` in x and y, unbounded in z), 0 = solid (default). Seen from outside and from below its
    top a shell box looks like the solid box, so ray casting treats it as solid; only the voxel labels
    (``sdf``) see the hollow interior."""

    kind: np.ndarray
    cls: np.ndarray
    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    shade: np.ndarray
    texture: np.ndarray
    shell: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.kind)
        if self.shell is None:
            self.shell = np.zeros(n)
        for name, shape in (("cls", (n,)), ("center", (n, 3)), ("size", (n, 3)), ("yaw", (n,)),
                            ("shade", (n,)), ("texture", (n,)), ("shell", (n,))):
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"Primitives.{name}: expected shape {shape}, got {np.shape(getattr(self, name))}")

    def __len__(self) -> int:
        return len(self.kind)

    @classmethod
    def empty(cls) -> "Primitives":
        return cls(np.zeros(0, np.int8), np.zeros(0, np.uint8), np.zeros((0, 3)), np.zeros((0, 3)),
                   np.zeros(0), np.zeros(0), np.zeros(0, np.int8))

    def take(self, index) -> "Primitives":
        """The primitives at ``index`` (int array or bool mask), in that order."""
        return Primitives(self.kind[index], self.cls[index], self.center[index], self.size[index], self.yaw[index],
                          self.shade[index], self.texture[index], self.shell[index])

    def half_extents(self) -> np.ndarray:
        """(P, 3) half extents of each primitive's world-axis-aligned bounding box."""
        c, s = np.abs(np.cos(self.yaw)), np.abs(np.sin(self.yaw))
        hx, hy, hz = self.size[:, 0], self.size[:, 1], self.size[:, 2]
        is_box = self.kind == BOX
        ex = np.where(is_box, c * hx + s * hy, hx)
        ey = np.where(is_box, s * hx + c * hy, hy)
        return np.stack([ex, ey, hz], axis=1)

    def aabb(self) -> np.ndarray:
        """(P, 2, 3): [min corner, max corner] of each primitive's bounding box."""
        e = self.half_extents()
        return np.stack([self.center - e, self.center + e], axis=1)

    def sdf(self, i: int, points: np.ndarray) -> np.ndarray:
        """Signed distance of points (..., 3) to primitive i (negative inside): exact for solids; for a
        shell box the intersection max(outer, -inner), exact inside and a lower bound outside."""
        d = self._solid_sdf(i, points)
        t = float(self.shell[i])
        if t > 0 and int(self.kind[i]) == BOX:
            lp = self.local_frame(i, points)
            hx, hy = self.size[i, 0] - t, self.size[i, 1] - t
            q = np.stack([np.abs(lp[..., 0]) - hx, np.abs(lp[..., 1]) - hy], axis=-1)
            inner = np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)
            d = np.maximum(d, -inner)
        return d

    def _solid_sdf(self, i: int, points: np.ndarray) -> np.ndarray:
        """Exact signed distance of points (..., 3) to primitive i as a solid (negative inside)."""
        p = points - self.center[i]
        k = int(self.kind[i])
        if k == SPHERE:
            return np.linalg.norm(p, axis=-1) - self.size[i, 0]
        if k == BOX:
            c, s = math.cos(self.yaw[i]), math.sin(self.yaw[i])
            lx = c * p[..., 0] + s * p[..., 1]
            ly = -s * p[..., 0] + c * p[..., 1]
            q = np.stack([np.abs(lx), np.abs(ly), np.abs(p[..., 2])], axis=-1) - self.size[i]
        elif k == CYLINDER:
            rho = np.hypot(p[..., 0], p[..., 1])
            q = np.stack([rho - self.size[i, 0], np.abs(p[..., 2]) - self.size[i, 2]], axis=-1)
        else:
            raise ValueError(f"primitive {i}: unknown kind {k}")
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        return outside + np.minimum(q.max(axis=-1), 0.0)

    def local_frame(self, i: int, points: np.ndarray) -> np.ndarray:
        """points (..., 3) in primitive i's local frame (boxes: rotated by -yaw; others: translated)."""
        p = points - self.center[i]
        if int(self.kind[i]) != BOX:
            return p
        c, s = math.cos(self.yaw[i]), math.sin(self.yaw[i])
        return np.stack([c * p[..., 0] + s * p[..., 1], -s * p[..., 0] + c * p[..., 1], p[..., 2]], axis=-1)


# -------------------------------------------------------------------------------------- the ground
@dataclass(frozen=True)
class Road:
    """A road strip along a straight line (curvature 0) or a circular arc.

    origin: centreline point at arc length s = 0; heading: direction of +s there (radians, from +x
    towards +y); curvature: 1/radius, > 0 curves left. The road covers |lat| < half_width for
    s_min <= s <= s_max (lat > 0 is left of the heading). A sidewalk of ``sidewalk_width`` runs along
    both edges; an optional central median (other_flat) of ``median_width``.
    """

    origin: tuple[float, float]
    heading: float
    curvature: float
    lanes: int
    lane_width: float
    sidewalk_width: float
    median_width: float = 0.0
    s_min: float = -math.inf
    s_max: float = math.inf

    @property
    def half_width(self) -> float:
        return 0.5 * self.lanes * self.lane_width

    def _centre(self) -> np.ndarray:
        left = np.array([-math.sin(self.heading), math.cos(self.heading)])
        return np.asarray(self.origin) + left / self.curvature

    def local(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """xy (..., 2) -> (lat (...), s (...)): lateral offset (left positive) and arc length."""
        x, y = xy[..., 0] - self.origin[0], xy[..., 1] - self.origin[1]
        ch, sh = math.cos(self.heading), math.sin(self.heading)
        if self.curvature == 0.0:
            return -sh * x + ch * y, ch * x + sh * y
        k = self.curvature
        cx, cy = self._centre()
        vx, vy = xy[..., 0] - cx, xy[..., 1] - cy
        rho = np.hypot(vx, vy)
        radius = 1.0 / abs(k)
        lat = np.where(k > 0, radius - rho, rho - radius)
        sign = 1.0 if k > 0 else -1.0
        ang = np.arctan2(-sign * vy, -sign * vx) - (self.heading + math.pi / 2)
        ang = (ang + math.pi) % (2 * math.pi) - math.pi
        return lat, ang / k

    def heading_at(self, s: np.ndarray | float) -> np.ndarray | float:
        return self.heading + self.curvature * s

    def point(self, s: np.ndarray | float, lat: np.ndarray | float) -> np.ndarray:
        """(s, lat) -> xy (..., 2)."""
        s = np.asarray(s, dtype=np.float64)
        lat = np.asarray(lat, dtype=np.float64)
        if self.curvature == 0.0:
            t = np.array([math.cos(self.heading), math.sin(self.heading)])
            n = np.array([-t[1], t[0]])
            return np.asarray(self.origin) + s[..., None] * t + lat[..., None] * n
        h = self.heading_at(s)
        left = np.stack([-np.sin(h), np.cos(h)], axis=-1)
        return self._centre() + (lat - 1.0 / self.curvature)[..., None] * left


@dataclass(frozen=True)
class Patch:
    """A rectangle of one ground class (parking lot = driveable_surface, plaza = other_flat; EMPTY = no
    ground, inside a building).
    center (x, y), half extents (along yaw, across), yaw radians."""

    center: tuple[float, float]
    half: tuple[float, float]
    yaw: float
    cls: int

    def contains(self, xy: np.ndarray) -> np.ndarray:
        x, y = xy[..., 0] - self.center[0], xy[..., 1] - self.center[1]
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return (np.abs(c * x + s * y) < self.half[0]) & (np.abs(-s * x + c * y) < self.half[1])


@dataclass(frozen=True)
class GroundLayout:
    """The ground plane's class map, by increasing precedence: terrain everywhere, sidewalks along the
    roads, patches, roads (with optional medians of other_flat)."""

    roads: tuple[Road, ...]
    patches: tuple[Patch, ...] = ()

    def _road_terms(self, xy: np.ndarray):
        lats, ss, dists = [], [], []
        for r in self.roads:
            lat, s = r.local(xy)
            inside_s = (s >= r.s_min) & (s <= r.s_max)
            lats.append(lat)
            ss.append(s)
            dists.append(np.where(inside_s, np.abs(lat) - r.half_width, np.inf))
        return lats, ss, dists

    def ground_class(self, xy: np.ndarray) -> np.ndarray:
        """xy (..., 2) -> class id (...) uint8 among GROUND_CLASSES, or EMPTY on a patch of class EMPTY
        (a building's interior)."""
        out = np.full(xy.shape[:-1], TERRAIN, dtype=np.uint8)
        if not self.roads:
            return out
        lats, _, dists = self._road_terms(xy)
        in_road = [d < 0 for d in dists]
        any_road = np.logical_or.reduce(in_road)
        side = np.logical_or.reduce([d < r.sidewalk_width for d, r in zip(dists, self.roads)])
        out[side & ~any_road] = SIDEWALK
        for patch in self.patches:
            out[patch.contains(xy)] = patch.cls
        out[any_road] = DRIVEABLE_SURFACE
        for i, r in enumerate(self.roads):
            if r.median_width <= 0:
                continue
            rest = [in_road[j] for j in range(len(self.roads)) if j != i]
            others = np.logical_or.reduce(rest) if rest else np.zeros_like(any_road)
            out[in_road[i] & (np.abs(lats[i]) < 0.5 * r.median_width) & ~others] = OTHER_FLAT
        return out

    def markings(self, xy: np.ndarray) -> np.ndarray:
        """xy (..., 2) -> bool (...): painted lane/edge lines (texture on driveable_surface only)."""
        out = np.zeros(xy.shape[:-1], dtype=bool)
        if not self.roads:
            return out
        lats, ss, dists = self._road_terms(xy)
        in_road = [d < 0 for d in dists]
        for i, r in enumerate(self.roads):
            others = [in_road[j] for j in range(len(self.roads)) if j != i]
            own = in_road[i] & ~np.logical_or.reduce(others) if others else in_road[i]
            a = np.abs(lats[i])
            line = (a > r.half_width - 0.45) & (a < r.half_width - 0.3)
            dash = (ss[i] - np.floor(ss[i] / 6.0) * 6.0) < 3.0
            for k in range(1, r.lanes):
                off = -r.half_width + k * r.lane_width
                near = np.abs(lats[i] - off) < 0.08
                solid = 2 * k == r.lanes and r.median_width <= 0
                line |= near & (dash | solid)
            if r.median_width > 0:
                line &= a > 0.5 * r.median_width
            out |= own & line
        return out


@dataclass
class Scene:
    """ground_z: height of the ground plane; layout: its class map; prims: the solid objects;
    style: the district style that drew it (for reports)."""

    ground_z: float
    layout: GroundLayout
    prims: Primitives
    style: str = ""
    extent: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    """(x_min, y_min, x_max, y_max) of the region objects were placed in."""


# ---------------------------------------------------------------------------------- scene drawing
@dataclass(frozen=True)
class _Style:
    building_len: tuple[float, float]
    building_depth: tuple[float, float]
    building_height: tuple[float, float]
    setback: tuple[float, float]
    building_gap: tuple[float, float]
    block_skip: float
    backfill: float           # extra (second-row) buildings per 1000 m^2 of extent
    parking_p: float          # probability of a parking lot (per road side)
    plaza_p: float            # probability of an other_flat plaza (per road side)
    street_tree_p: float
    tree_density: float       # trees per 100 m^2 of free terrain (attempts)
    bush_density: float
    car_gap: tuple[float, float]
    parked_p: float
    ped_per_m: float
    wall_p: float
    hedge_p: float


STYLES = {
    "urban": _Style(
        building_len=(8, 22), building_depth=(8, 16), building_height=(7, 22), setback=(0.5, 3.0),
        building_gap=(0.0, 4.0), block_skip=0.15, backfill=0.25, parking_p=0.4, plaza_p=0.12, street_tree_p=0.55,
        tree_density=0.12, bush_density=0.05, car_gap=(8, 40), parked_p=0.45, ped_per_m=1 / 8, wall_p=0.15,
        hedge_p=0.15),
    "suburban": _Style(
        building_len=(6, 12), building_depth=(6, 11), building_height=(3.5, 8), setback=(2.0, 6.0),
        building_gap=(4.0, 12.0), block_skip=0.3, backfill=0.1, parking_p=0.4, plaza_p=0.08, street_tree_p=0.7,
        tree_density=0.35, bush_density=0.3, car_gap=(12, 60), parked_p=0.35, ped_per_m=1 / 25, wall_p=0.3,
        hedge_p=0.45),
    "open": _Style(
        building_len=(6, 16), building_depth=(6, 14), building_height=(3.0, 6.5), setback=(4.0, 12.0),
        building_gap=(15.0, 40.0), block_skip=0.5, backfill=0.05, parking_p=0.45, plaza_p=0.05, street_tree_p=0.45,
        tree_density=0.6, bush_density=0.5, car_gap=(14, 60), parked_p=0.2, ped_per_m=1 / 60, wall_p=0.15,
        hedge_p=0.3),
}
STYLE_PROBS = {"urban": 0.5, "suburban": 0.35, "open": 0.15}

BUILDING_WALL = 0.5
"""Wall thickness (metres) of the hollow buildings: SurroundOcc / Occ3D GT comes from accumulated LiDAR
and holds facades, not solid blocks (a solid block made manmade 41 % of the occupied voxels)."""

EGO_HALF = (1.1, 2.7)
"""Half extents (x, y) of the ego vehicle footprint, centred at (0, 0.5) in the LiDAR frame; kept free."""
EGO_CENTRE = (0.0, 0.5)


class _Footprints:
    """2D occupancy bitmap of what has been placed (0.25 m cells), to keep objects apart."""

    def __init__(self, extent: tuple[float, float, float, float], res: float = 0.25) -> None:
        self.x0, self.y0 = extent[0], extent[1]
        self.res = res
        self.nx = int(math.ceil((extent[2] - extent[0]) / res))
        self.ny = int(math.ceil((extent[3] - extent[1]) / res))
        self.grid = np.zeros((self.nx, self.ny), dtype=bool)

    def _cells(self, cx, cy, hx, hy, yaw, circle: bool):
        ex = abs(math.cos(yaw)) * hx + abs(math.sin(yaw)) * hy if not circle else hx
        ey = abs(math.sin(yaw)) * hx + abs(math.cos(yaw)) * hy if not circle else hx
        i0 = max(int(math.floor((cx - ex - self.x0) / self.res)), 0)
        i1 = min(int(math.ceil((cx + ex - self.x0) / self.res)), self.nx)
        j0 = max(int(math.floor((cy - ey - self.y0) / self.res)), 0)
        j1 = min(int(math.ceil((cy + ey - self.y0) / self.res)), self.ny)
        if i1 <= i0 or j1 <= j0:
            return slice(0, 0), slice(0, 0), np.zeros((0, 0), bool)
        px = self.x0 + (np.arange(i0, i1) + 0.5) * self.res - cx
        py = self.y0 + (np.arange(j0, j1) + 0.5) * self.res - cy
        px, py = np.meshgrid(px, py, indexing="ij")
        if circle:
            m = px * px + py * py <= hx * hx
        else:
            c, s = math.cos(yaw), math.sin(yaw)
            m = (np.abs(c * px + s * py) <= hx) & (np.abs(-s * px + c * py) <= hy)
        return slice(i0, i1), slice(j0, j1), m

    def free(self, cx, cy, hx, hy=0.0, yaw=0.0, circle=False) -> bool:
        si, sj, m = self._cells(cx, cy, hx, hy, yaw, circle)
        return not bool((self.grid[si, sj] & m).any())

    def mark(self, cx, cy, hx, hy=0.0, yaw=0.0, circle=False) -> None:
        si, sj, m = self._cells(cx, cy, hx, hy, yaw, circle)
        self.grid[si, sj] |= m


class _Builder:
    """Collects primitives and keeps footprints apart."""

    def __init__(self, rng: np.random.Generator, layout: GroundLayout, ground_z: float,
                 extent: tuple[float, float, float, float]) -> None:
        self.rng = rng
        self.layout = layout
        self.g = ground_z
        self.extent = extent
        self.fp = _Footprints(extent)
        self.rows: list[tuple] = []
        self.holes: list[Patch] = []
        """Building interiors: ground patches of class EMPTY, added to the layout by ``generate_scene``."""

    # ------------------------------------------------------------------ checks
    def in_extent(self, x: float, y: float) -> bool:
        e = self.extent
        return e[0] <= x <= e[2] and e[1] <= y <= e[3]

    def ground_ok(self, cx, cy, hx, hy, yaw, allowed: tuple[int, ...], circle=False) -> bool:
        """All of a 5x5 sample grid over the footprint lies on ground classes in ``allowed``."""
        u = np.linspace(-1.0, 1.0, 5)
        a, b = np.meshgrid(u, u, indexing="ij")
        if circle:
            px, py = cx + hx * a.ravel() * 0.71, cy + hx * b.ravel() * 0.71
        else:
            c, s = math.cos(yaw), math.sin(yaw)
            lx, ly = hx * a.ravel(), hy * b.ravel()
            px, py = cx + c * lx - s * ly, cy + s * lx + c * ly
        cls = self.layout.ground_class(np.stack([px, py], axis=-1))
        return bool(np.isin(cls, allowed).all())

    def try_rect(self, cx, cy, hx, hy, yaw, allowed, margin=0.3) -> bool:
        if not self.in_extent(cx, cy):
            return False
        if not self.fp.free(cx, cy, hx + margin, hy + margin, yaw):
            return False
        if not self.ground_ok(cx, cy, hx, hy, yaw, allowed):
            return False
        self.fp.mark(cx, cy, hx, hy, yaw)
        return True

    def try_circle(self, cx, cy, r, allowed, margin=0.2) -> bool:
        if not self.in_extent(cx, cy):
            return False
        if not self.fp.free(cx, cy, r + margin, circle=True):
            return False
        if not self.ground_ok(cx, cy, r, r, 0.0, allowed, circle=True):
            return False
        self.fp.mark(cx, cy, r, circle=True)
        return True

    # -------------------------------------------------------------- primitives
    def box(self, cls, cx, cy, z0, z1, length, width, yaw, shade=1.0, texture=TEXTURE_PLAIN, shell=0.0):
        self.rows.append((BOX, cls, cx, cy, 0.5 * (z0 + z1), 0.5 * length, 0.5 * width, 0.5 * (z1 - z0),
                          yaw, shade, texture, shell))

    def building(self, cx, cy, height, length, depth, yaw, texture) -> None:
        """A hollow facade box (manmade, walls BUILDING_WALL thick, no roof) whose interior has no ground
        (real occupancy GT never sees inside a building)."""
        self.box(MANMADE, cx, cy, self.g, self.g + height, length, depth, yaw, self.jitter(), texture, BUILDING_WALL)
        half = (0.5 * length - BUILDING_WALL, 0.5 * depth - BUILDING_WALL)
        if min(half) > 0:
            self.holes.append(Patch((cx, cy), half, yaw, EMPTY))

    def cylinder(self, cls, cx, cy, z0, z1, r, shade=1.0, texture=TEXTURE_PLAIN):
        self.rows.append((CYLINDER, cls, cx, cy, 0.5 * (z0 + z1), r, r, 0.5 * (z1 - z0), 0.0, shade, texture, 0.0))

    def sphere(self, cls, cx, cy, cz, r, shade=1.0, texture=TEXTURE_LEAVES):
        self.rows.append((SPHERE, cls, cx, cy, cz, r, r, r, 0.0, shade, texture, 0.0))

    def jitter(self, spread=0.12) -> float:
        return float(1.0 + self.rng.uniform(-spread, spread))

    def finish(self) -> Primitives:
        if not self.rows:
            return Primitives.empty()
        a = np.array(self.rows, dtype=np.float64)
        return Primitives(
            kind=a[:, 0].astype(np.int8), cls=a[:, 1].astype(np.uint8), center=a[:, 2:5].copy(),
            size=a[:, 5:8].copy(), yaw=a[:, 8].copy(), shade=a[:, 9].copy(), texture=a[:, 10].astype(np.int8),
            shell=a[:, 11].copy(),
        )


def _uniform(rng: np.random.Generator, lohi: tuple[float, float]) -> float:
    return float(rng.uniform(lohi[0], lohi[1]))


def _s_range(road: Road, extent, pad: float = 15.0) -> tuple[float, float] | None:
    """Arc-length interval over which the road's centreline is within the (padded) extent."""
    s = np.arange(-400.0, 400.0, 1.0)
    s = s[(s >= road.s_min) & (s <= road.s_max)]
    xy = road.point(s, np.zeros_like(s))
    m = ((xy[:, 0] >= extent[0] - pad) & (xy[:, 0] <= extent[2] + pad)
         & (xy[:, 1] >= extent[1] - pad) & (xy[:, 1] <= extent[3] + pad))
    if not m.any():
        return None
    return float(s[m].min()), float(s[m].max())


def _roads_in(roads, extent, pad: float = 15.0):
    """(road, arc-length interval) for each road whose centreline enters the (padded) extent, in order."""
    for road in roads:
        rs = _s_range(road, extent, pad)
        if rs is not None:
            yield road, rs


def _road_sides(roads, extent, pad: float = 15.0):
    """(road, arc-length interval, side) for side -1.0 then +1.0 of each road of :func:`_roads_in`."""
    for road, rs in _roads_in(roads, extent, pad):
        for side in (-1.0, 1.0):
            yield road, rs, side


# ------------------------------------------------------------------------------------------ layout
def _sample_layout(rng: np.random.Generator, extent, style: str) -> GroundLayout:
    half = 0.5 * min(extent[2] - extent[0], extent[3] - extent[1])
    lanes = int(rng.choice([3, 4, 4, 6, 6] if style == "urban" else [2, 3, 4, 4]))
    lane_w = float(rng.uniform(3.0, 3.6))
    sidewalk = float(rng.uniform(3.0, 6.0) if style == "urban" else rng.uniform(2.0, 3.5))
    hw = 0.5 * lanes * lane_w
    heading = math.pi / 2 + math.radians(float(rng.uniform(-20.0, 20.0)))
    ego_lat = float(rng.uniform(-hw + 1.4, hw - 1.4))
    curvature = 0.0
    if rng.random() < 0.4:
        curvature = float(rng.choice([-1.0, 1.0]) / rng.uniform(70.0, 250.0))
    median = float(rng.uniform(1.2, 3.0)) if lanes >= 4 and rng.random() < 0.4 else 0.0
    # origin: the centreline point whose lateral offset puts the ego (at 0, 0) at +ego_lat ... i.e. the
    # ego is ego_lat to the left of the centreline; the road then passes through the ego position.
    left = np.array([-math.sin(heading), math.cos(heading)])
    origin = tuple(float(v) for v in (-ego_lat * left))
    main = Road(origin, heading, curvature, lanes, lane_w, sidewalk, median)
    if curvature != 0.0:
        limit = min(0.5 * math.pi / abs(curvature), 300.0)
        main = Road(origin, heading, curvature, lanes, lane_w, sidewalk, median, -limit, limit)
    roads = [main]
    n_cross = 0
    if rng.random() < 0.8:
        n_cross = 1
    if rng.random() < (0.6 if half > 40 else 0.35):
        n_cross += 1
    used_s: list[float] = []
    for _ in range(n_cross):
        for _attempt in range(8):
            s0 = float(rng.uniform(-0.85 * half, 0.85 * half))
            if all(abs(s0 - t) > 25.0 for t in used_s):
                break
        else:
            break
        used_s.append(s0)
        c_lanes = int(rng.choice([2, 2, 3, 4]))
        c_w = float(rng.uniform(3.0, 3.6))
        angle = float(main.heading_at(s0)) + math.pi / 2 + math.radians(float(rng.uniform(-25.0, 25.0)))
        start = tuple(float(v) for v in main.point(s0, 0.0))
        t_junction = rng.random() < 0.3
        if t_junction and rng.random() < 0.5:
            angle += math.pi
        roads.append(Road(start, angle, 0.0, c_lanes, c_w, float(rng.uniform(1.5, 4.0)), 0.0,
                          0.0 if t_junction else -math.inf, math.inf))
    return GroundLayout(tuple(roads), _sample_patches(rng, roads, extent, STYLES[style]))


def _sample_patches(rng: np.random.Generator, roads: list[Road], extent, st: "_Style") -> tuple[Patch, ...]:
    """Parking lots (driveable) opening onto a road, plazas (other_flat) behind a sidewalk."""
    out = []
    for road, rs, side in _road_sides(roads, extent, pad=0.0):
        for cls, p in ((DRIVEABLE_SURFACE, st.parking_p), (OTHER_FLAT, st.plaza_p)):
            if rng.random() >= p:
                continue
            length = float(rng.uniform(14.0, 32.0))
            depth = float(rng.uniform(12.0, 24.0) if cls == DRIVEABLE_SURFACE else rng.uniform(6.0, 16.0))
            s0 = float(rng.uniform(rs[0], rs[1]))
            inner = road.half_width if cls == DRIVEABLE_SURFACE else road.half_width + road.sidewalk_width
            cx, cy = road.point(s0, side * (inner + 0.5 * depth))
            out.append(Patch((float(cx), float(cy)), (0.5 * length, 0.5 * depth), float(road.heading_at(s0)), cls))
    return tuple(out)


# ------------------------------------------------------------------------------------------ objects
def _place_buildings(b: _Builder, st: _Style) -> None:
    rng = b.rng
    allowed = (TERRAIN,)
    for road, rs, side in _road_sides(b.layout.roads, b.extent):
        s = rs[0] + float(rng.uniform(0.0, 6.0))
        while s < rs[1]:
            length = _uniform(rng, st.building_len)
            if rng.random() < st.block_skip:
                s += length + _uniform(rng, st.building_gap)
                continue
            depth = _uniform(rng, st.building_depth)
            height = _uniform(rng, st.building_height)
            lat = side * (road.half_width + road.sidewalk_width + _uniform(rng, st.setback) + 0.5 * depth)
            sc = s + 0.5 * length
            cx, cy = road.point(sc, lat)
            yaw = float(road.heading_at(sc))
            if b.try_rect(float(cx), float(cy), 0.5 * length, 0.5 * depth, yaw, allowed, margin=0.5):
                b.building(float(cx), float(cy), height, length, depth, yaw,
                           TEXTURE_WINDOWS if height > 3.0 else TEXTURE_PLAIN)
            s += length + _uniform(rng, st.building_gap)
    # second-row buildings anywhere on free terrain
    e = b.extent
    area = (e[2] - e[0]) * (e[3] - e[1])
    for _ in range(int(rng.poisson(st.backfill * area / 1000.0))):
        x, y = float(rng.uniform(e[0], e[2])), float(rng.uniform(e[1], e[3]))
        length, depth = _uniform(rng, st.building_len), _uniform(rng, st.building_depth)
        height = _uniform(rng, st.building_height)
        yaw = float(b.layout.roads[0].heading_at(0.0)) + float(rng.choice([0.0, math.pi / 2]))
        yaw += math.radians(float(rng.uniform(-10, 10)))
        if b.try_rect(x, y, 0.5 * length, 0.5 * depth, yaw, allowed, margin=1.0):
            b.building(x, y, height, length, depth, yaw, TEXTURE_WINDOWS)


def _place_boundaries(b: _Builder, st: _Style) -> None:
    """Walls (manmade) and hedges (vegetation) along property lines, beside the sidewalks."""
    rng = b.rng
    for road, rs, side in _road_sides(b.layout.roads, b.extent):
        s = rs[0]
        while s < rs[1]:
            seg = float(rng.uniform(5.0, 20.0))
            u = rng.random()
            sc = s + 0.5 * seg
            if u < st.wall_p + st.hedge_p:
                wall = u < st.wall_p
                thick = 0.3 if wall else float(rng.uniform(0.7, 1.1))
                height = float(rng.uniform(0.8, 2.2)) if wall else float(rng.uniform(0.8, 1.6))
                lat = side * (road.half_width + road.sidewalk_width + 0.3 + 0.5 * thick)
                cx, cy = road.point(sc, lat)
                yaw = float(road.heading_at(sc))
                if b.try_rect(float(cx), float(cy), 0.5 * seg, 0.5 * thick, yaw, (TERRAIN,), margin=0.2):
                    b.box(MANMADE if wall else VEGETATION, float(cx), float(cy), b.g, b.g + height, seg, thick,
                          yaw, b.jitter(), TEXTURE_PLAIN if wall else TEXTURE_LEAVES)
            s += seg + float(rng.uniform(2.0, 15.0))


def _tree(b: _Builder, x: float, y: float, allowed, scale: float = 1.0) -> bool:
    rng = b.rng
    crown = float(rng.uniform(1.2, 2.8)) * scale
    trunk_h = float(rng.uniform(1.6, 3.2)) * scale
    trunk_r = float(rng.uniform(0.18, 0.32))
    if not b.in_extent(x, y) or not b.fp.free(x, y, 0.8 * crown, circle=True):
        return False
    if not b.ground_ok(x, y, trunk_r + 0.3, trunk_r + 0.3, 0.0, allowed, circle=True):
        return False
    b.fp.mark(x, y, trunk_r + 0.2, circle=True)
    b.cylinder(VEGETATION, x, y, b.g, b.g + trunk_h + 0.5 * crown, trunk_r, 0.6 * b.jitter(0.1))
    b.sphere(VEGETATION, x, y, b.g + trunk_h + 0.8 * crown, crown, b.jitter())
    return True


def _place_street_furniture(b: _Builder, st: _Style) -> None:
    """Street lamps / sign poles (manmade) on the sidewalks and street trees along them."""
    rng = b.rng
    for road, rs, side in _road_sides(b.layout.roads, b.extent):
        s = rs[0] + float(rng.uniform(0, 10))
        while s < rs[1]:
            lat = side * (road.half_width + 0.45)
            x, y = road.point(s, lat)
            if b.try_circle(float(x), float(y), 0.16, (SIDEWALK,), margin=0.3):
                tall = rng.random() < 0.6
                b.cylinder(MANMADE, float(x), float(y), b.g, b.g + (rng.uniform(5.0, 8.0) if tall else 2.6),
                           0.16, b.jitter())
            s += float(rng.uniform(15.0, 35.0))
        if rng.random() > st.street_tree_p:
            continue
        s = rs[0] + float(rng.uniform(0, 8))
        spacing = float(rng.uniform(7.0, 14.0))
        on_terrain = road.sidewalk_width < 2.5
        while s < rs[1]:
            if on_terrain:
                lat = side * (road.half_width + road.sidewalk_width + 1.8)
                allowed = (TERRAIN,)
            else:
                lat = side * (road.half_width + road.sidewalk_width - 0.9)
                allowed = (SIDEWALK,)
            x, y = road.point(s, lat)
            _tree(b, float(x), float(y), allowed)
            s += spacing * float(rng.uniform(0.8, 1.25))


def _place_vegetation(b: _Builder, st: _Style) -> None:
    rng = b.rng
    e = b.extent
    area = (e[2] - e[0]) * (e[3] - e[1])
    for _ in range(int(rng.poisson(st.tree_density * area / 100.0))):
        x, y = float(rng.uniform(e[0], e[2])), float(rng.uniform(e[1], e[3]))
        _tree(b, x, y, (TERRAIN,), scale=float(rng.uniform(0.8, 1.3)))
    for _ in range(int(rng.poisson(st.bush_density * area / 100.0))):
        x, y = float(rng.uniform(e[0], e[2])), float(rng.uniform(e[1], e[3]))
        r = float(rng.uniform(0.5, 1.3))
        if b.try_circle(x, y, 0.9 * r, (TERRAIN,), margin=0.2):
            b.sphere(VEGETATION, x, y, b.g + float(rng.uniform(0.0, 0.4)) * r, r, b.jitter())


# vehicle type -> (probability, length range, width range, height range)
_VEHICLES = {
    CAR: (0.72, (3.8, 5.0), (1.7, 2.0), (1.4, 1.75)),
    TRUCK: (0.10, (6.5, 10.0), (2.3, 2.6), (2.8, 3.6)),
    BUS: (0.06, (10.0, 12.5), (2.5, 2.8), (3.0, 3.4)),
    MOTORCYCLE: (0.07, (1.9, 2.2), (0.7, 0.9), (1.3, 1.5)),
    BICYCLE: (0.05, (1.6, 1.8), (0.5, 0.65), (1.0, 1.2)),
}


def _vehicle(b: _Builder, cls: int, x: float, y: float, yaw: float, length: float, width: float, height: float) -> None:
    """Vehicle primitives centred at (x, y), facing ``yaw``."""
    rng = b.rng
    g = b.g
    fx, fy = math.cos(yaw), math.sin(yaw)
    shade = b.jitter(0.15)
    if cls == CAR:
        b.box(CAR, x, y, g, g + 0.58 * height, length, width, yaw, shade)
        off = -0.06 * length
        b.box(CAR, x + off * fx, y + off * fy, g + 0.58 * height, g + height, 0.55 * length, 0.9 * width, yaw,
              0.75 * shade)
    elif cls == TRUCK:
        cab = 2.2
        if rng.random() < 0.3:  # tractor + trailer (the trailer is its own class)
            cab_x, cab_y = x + (0.5 * length - 0.5 * cab) * fx, y + (0.5 * length - 0.5 * cab) * fy
            b.box(TRUCK, cab_x, cab_y, g, g + 0.9 * height, cab, width, yaw, shade)
            tl = length - cab - 0.4
            tx, ty = x - (0.5 * length - 0.5 * tl) * fx, y - (0.5 * length - 0.5 * tl) * fy
            b.box(TRAILER, tx, ty, g + 0.25, g + height + 0.3, tl, width, yaw, b.jitter(0.1))
        else:
            cab_x, cab_y = x + (0.5 * length - 0.5 * cab) * fx, y + (0.5 * length - 0.5 * cab) * fy
            b.box(TRUCK, cab_x, cab_y, g, g + 0.8 * height, cab, width, yaw, shade)
            cl = length - cab - 0.3
            cx, cy = x - (0.5 * length - 0.5 * cl) * fx, y - (0.5 * length - 0.5 * cl) * fy
            b.box(TRUCK, cx, cy, g, g + height, cl, width, yaw, 0.9 * shade)
    elif cls == BUS:
        b.box(BUS, x, y, g, g + height, length, width, yaw, shade)
    else:  # two-wheelers: a box (plus a rider for motorcycles, same class as in nuScenes lidarseg)
        b.box(cls, x, y, g, g + height, length, width, yaw, shade)


def _draw_vehicle_type(rng: np.random.Generator) -> int:
    keys = list(_VEHICLES)
    p = np.array([_VEHICLES[k][0] for k in keys])
    return int(keys[int(rng.choice(len(keys), p=p / p.sum()))])


def _place_vehicles(b: _Builder, st: _Style) -> None:
    rng = b.rng
    road_only = (DRIVEABLE_SURFACE, OTHER_FLAT)
    for road, rs in _roads_in(b.layout.roads, b.extent, pad=0.0):
        hw, lw = road.half_width, road.lane_width
        parked = {side: rng.random() < st.parked_p for side in (-1.0, 1.0)}
        for lane in range(road.lanes):
            lat = -hw + (lane + 0.5) * lw
            side = -1.0 if lat < 0 else 1.0
            outer = lane == 0 or lane == road.lanes - 1
            is_parking = outer and parked[side] and road.lanes >= 2
            backward = lat > 0  # right-hand traffic: lanes left of the heading drive against it
            s = rs[0] + float(rng.uniform(0.0, 10.0))
            while s < rs[1]:
                cls = CAR if is_parking else _draw_vehicle_type(rng)
                _, lr, wr, hr = _VEHICLES[cls]
                length, width, height = _uniform(rng, lr), _uniform(rng, wr), _uniform(rng, hr)
                sc = s + 0.5 * length
                lat_c = lat + float(rng.normal(0.0, 0.2))
                if is_parking:
                    lat_c = side * (hw - 0.5 * width - 0.3)
                if cls == BICYCLE:
                    lat_c = side * (hw - 0.6)
                x, y = road.point(sc, lat_c)
                yaw = float(road.heading_at(sc)) + (math.pi if backward else 0.0) + float(rng.normal(0.0, 0.03))
                if b.try_rect(float(x), float(y), 0.5 * length, 0.5 * width, yaw, road_only, margin=0.4):
                    _vehicle(b, cls, float(x), float(y), yaw, length, width, height)
                gap = float(rng.uniform(1.0, 8.0)) if is_parking else _uniform(rng, st.car_gap)
                s += length + gap


def _place_lot_cars(b: _Builder) -> None:
    """Rows of perpendicular-parked cars on the parking lots."""
    rng = b.rng
    for patch in b.layout.patches:
        if patch.cls != DRIVEABLE_SURFACE:
            continue
        c, s = math.cos(patch.yaw), math.sin(patch.yaw)
        fill = float(rng.uniform(0.1, 0.45))
        for row in (-1.0, 1.0):
            v = row * (patch.half[1] - 3.0)
            u = -patch.half[0] + 1.5
            while u < patch.half[0] - 1.5:
                if rng.random() < fill:
                    _, lr, wr, hr = _VEHICLES[CAR]
                    length, width, height = _uniform(rng, lr), _uniform(rng, wr), _uniform(rng, hr)
                    x = patch.center[0] + c * u - s * v
                    y = patch.center[1] + s * u + c * v
                    yaw = patch.yaw + math.pi / 2 + (0.0 if rng.random() < 0.5 else math.pi) + float(rng.normal(0, 0.05))
                    if b.try_rect(x, y, 0.5 * length, 0.5 * width, yaw, (DRIVEABLE_SURFACE,), margin=0.2):
                        _vehicle(b, CAR, x, y, yaw, length, width, height)
                u += 2.7


def _pedestrian(b: _Builder, x: float, y: float, allowed) -> bool:
    rng = b.rng
    r = float(rng.uniform(0.24, 0.34))
    if not b.try_circle(x, y, r, allowed, margin=0.15):
        return False
    b.cylinder(PEDESTRIAN, x, y, b.g, b.g + float(rng.uniform(1.5, 1.9)), r, b.jitter(0.15))
    return True


def _place_pedestrians(b: _Builder, st: _Style) -> None:
    rng = b.rng
    for road, rs, side in _road_sides(b.layout.roads, b.extent, pad=0.0):
        length = rs[1] - rs[0]
        for _ in range(int(rng.poisson(st.ped_per_m * length))):
            s = float(rng.uniform(*rs))
            lat = side * (road.half_width + float(rng.uniform(0.4, road.sidewalk_width - 0.4)))
            x, y = road.point(s, lat)
            n = 1 if rng.random() < 0.7 else int(rng.integers(2, 4))
            for k in range(n):
                _pedestrian(b, float(x) + 0.8 * k * float(rng.normal()), float(y) + 0.8 * k * float(rng.normal()),
                            (SIDEWALK, TERRAIN))
    # people crossing the road at a crossing (near the cross road's start point)
    for road in b.layout.roads[1:]:
        if rng.random() < 0.35:
            s = float(rng.uniform(-6.0, 6.0)) + b.layout.roads[0].half_width + 2.0
            for _ in range(int(rng.integers(1, 4))):
                lat = float(rng.uniform(-road.half_width, road.half_width))
                x, y = road.point(s + float(rng.uniform(-1.0, 1.0)), lat)
                _pedestrian(b, float(x), float(y), (DRIVEABLE_SURFACE,))


def _place_construction(b: _Builder) -> None:
    """A lane closed by traffic cones with barriers; jersey barriers along a road edge."""
    rng = b.rng
    road = b.layout.roads[int(rng.integers(len(b.layout.roads)))]
    rs = _s_range(road, b.extent, pad=0.0)
    if rs is None:
        return
    if rng.random() < 0.45:
        side = float(rng.choice([-1.0, 1.0]))
        line = side * (road.half_width - road.lane_width)
        s0 = float(rng.uniform(*rs))
        n = int(rng.integers(4, 11))
        spacing = float(rng.uniform(2.0, 3.5))
        for k in range(n):
            x, y = road.point(s0 + k * spacing, line)
            r = float(rng.uniform(0.2, 0.26))
            if b.try_circle(float(x), float(y), r, (DRIVEABLE_SURFACE,), margin=0.1):
                b.cylinder(TRAFFIC_CONE, float(x), float(y), b.g, b.g + float(rng.uniform(0.55, 0.8)), r, b.jitter(0.1))
        # barriers across the closed lane at its start
        lat0 = side * (road.half_width - 0.5 * road.lane_width)
        yaw = float(road.heading_at(s0)) + math.pi / 2
        for k in (-1, 0, 1):
            x, y = road.point(s0 - 1.5, lat0 + k * 1.05)
            if b.try_rect(float(x), float(y), 0.5, 0.2, yaw, (DRIVEABLE_SURFACE,), margin=0.05):
                b.box(BARRIER, float(x), float(y), b.g, b.g + float(rng.uniform(0.8, 1.1)), 1.0, 0.4, yaw, b.jitter(0.1))
    if rng.random() < 0.3:
        side = float(rng.choice([-1.0, 1.0]))
        s = float(rng.uniform(*rs))
        for _ in range(int(rng.integers(3, 12))):
            length = float(rng.uniform(1.8, 2.2))
            x, y = road.point(s + 0.5 * length, side * (road.half_width - 0.35))
            yaw = float(road.heading_at(s))
            if b.try_rect(float(x), float(y), 0.5 * length, 0.2, yaw, (DRIVEABLE_SURFACE, SIDEWALK), margin=0.02):
                b.box(BARRIER, float(x), float(y), b.g, b.g + float(rng.uniform(0.8, 1.0)), length, 0.4, yaw,
                      b.jitter(0.1))
            s += length + 0.1


def generate_scene(
    rng: np.random.Generator,
    extent: tuple[float, float, float, float],
    ground_z: float,
    style: str | None = None,
) -> Scene:
    """Draw one scene. extent = (x_min, y_min, x_max, y_max) of the region to populate (metres)."""
    if not (extent[2] > extent[0] and extent[3] > extent[1]):
        raise ValueError(f"scene extent must have x_max > x_min and y_max > y_min, got {extent}")
    if style is None:
        names = list(STYLE_PROBS)
        style = names[int(rng.choice(len(names), p=np.array([STYLE_PROBS[n] for n in names])))]
    if style not in STYLES:
        raise ValueError(f"scene style must be one of {sorted(STYLES)}, got {style!r}")
    st = STYLES[style]
    layout = _sample_layout(rng, extent, style)
    b = _Builder(rng, layout, ground_z, extent)
    b.fp.mark(EGO_CENTRE[0], EGO_CENTRE[1], EGO_HALF[0] + 0.6, EGO_HALF[1] + 1.0, 0.0)
    _place_construction(b)
    _place_buildings(b, st)
    _place_boundaries(b, st)
    _place_street_furniture(b, st)
    _place_vehicles(b, st)
    _place_lot_cars(b)
    _place_pedestrians(b, st)
    _place_vegetation(b, st)
    layout = GroundLayout(layout.roads, layout.patches + tuple(b.holes))
    return Scene(ground_z=ground_z, layout=layout, prims=b.finish(), style=style, extent=tuple(extent))
