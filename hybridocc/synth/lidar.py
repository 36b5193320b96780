"""A simulated spinning 32-beam LiDAR (nuScenes HDL-32E-like) ray-cast against a Scene.

Beams: 32 elevations evenly spaced over [-30.67, +10.67] degrees (ring 0 = lowest, as in the real
nuScenes sweeps), ``num_azimuths`` columns over 360 degrees, returns up to ``max_range`` metres.
Points are written like nuScenes ``.pcd.bin`` rows: x, y, z, intensity (0..255, class dependent),
ring index, in azimuth-major (firing) order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hybridocc.synth.raycast import HIT_GROUND, HIT_PRIM, SpinningRays, cast
from hybridocc.synth.scene import (
    BARRIER, BICYCLE, BUS, CAR, CONSTRUCTION_VEHICLE, DRIVEABLE_SURFACE, MANMADE, MOTORCYCLE, NUM_CLASSES,
    OTHER_FLAT, PEDESTRIAN, SIDEWALK, TERRAIN, TRAFFIC_CONE, TRAILER, TRUCK, VEGETATION, Scene,
)

# Mean return intensity per class (nuScenes sweeps: median ~12, 95th percentile ~65).
INTENSITY = np.full(NUM_CLASSES, 10.0)
INTENSITY[[DRIVEABLE_SURFACE, OTHER_FLAT, SIDEWALK, TERRAIN]] = (8.0, 10.0, 14.0, 6.0)
INTENSITY[[MANMADE, VEGETATION]] = (20.0, 12.0)
INTENSITY[[CAR, TRUCK, BUS, TRAILER, CONSTRUCTION_VEHICLE]] = (30.0, 25.0, 30.0, 25.0, 25.0)
INTENSITY[[MOTORCYCLE, BICYCLE, PEDESTRIAN]] = (30.0, 20.0, 10.0)
INTENSITY[[BARRIER, TRAFFIC_CONE]] = (60.0, 100.0)
MARKING_INTENSITY = 45.0


@dataclass(frozen=True)
class LidarSpec:
    """elevations_deg: beam elevations, ascending (ring i = elevations_deg[i]); num_azimuths: columns
    per revolution; max_range: metres; range_noise: std of the Gaussian range error (metres)."""

    elevations_deg: tuple[float, ...] = tuple(float(v) for v in np.linspace(-30.67, 10.67, 32))
    num_azimuths: int = 1084
    max_range: float = 70.0
    range_noise: float = 0.01

    def rays(self, origin=(0.0, 0.0, 0.0)) -> SpinningRays:
        return SpinningRays.create(np.asarray(origin, dtype=np.float64), self.elevations_deg, self.num_azimuths)


@dataclass
class LidarScan:
    """points (N, 5) float32 [x, y, z, intensity, ring]; origin (3,); dirs (N, 3) unit beam
    directions; ranges (N,) noiseless distances to the hit surface; cls (N,) class of the surface hit."""

    points: np.ndarray
    origin: np.ndarray
    dirs: np.ndarray
    ranges: np.ndarray
    cls: np.ndarray


def simulate_lidar(
    scene: Scene, rays: SpinningRays, rng: np.random.Generator, spec: LidarSpec = LidarSpec()
) -> LidarScan:
    """One sweep. ``rays`` = ``spec.rays(origin)`` (built once and reused across scenes)."""
    hits = cast(rays, scene, max_t=spec.max_range)
    # azimuth-major order: transpose (rings, azimuths) -> (azimuths, rings)
    what = hits.what.T.reshape(-1)
    keep = what != 0
    t = hits.t.T.reshape(-1)[keep]
    dirs = rays.dirs.transpose(1, 0, 2).reshape(-1, 3)[keep]
    ring = np.broadcast_to(np.arange(rays.shape[0])[None, :], (rays.shape[1], rays.shape[0])).reshape(-1)[keep]
    prim = hits.prim.T.reshape(-1)[keep]
    surf = hits.points.transpose(1, 0, 2).reshape(-1, 3)[keep]
    w = what[keep]
    cls = np.zeros(len(t), dtype=np.uint8)
    ground = w == HIT_GROUND
    cls[ground] = scene.layout.ground_class(surf[ground, :2])
    on_prim = w == HIT_PRIM
    cls[on_prim] = scene.prims.cls[prim[on_prim]]
    base = INTENSITY[cls]
    marked = np.zeros(len(t), dtype=bool)
    marked[ground] = scene.layout.markings(surf[ground, :2])
    base = np.where(marked, MARKING_INTENSITY, base)
    intensity = np.clip(np.rint(base * (1.0 + 0.25 * rng.standard_normal(len(t)))), 0, 255)
    noisy = t + spec.range_noise * rng.standard_normal(len(t))
    xyz = rays.origin + noisy[:, None] * dirs
    points = np.concatenate([xyz, intensity[:, None], ring[:, None].astype(np.float64)], axis=1).astype(np.float32)
    return LidarScan(points=points, origin=rays.origin.copy(), dirs=dirs, ranges=t, cls=cls)
