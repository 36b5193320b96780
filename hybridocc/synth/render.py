"""Camera images of a Scene by vectorised ray casting (raycast.py), plus JPEG encoding.

Colour of a hit = PALETTE[class] x (AMBIENT + DIFFUSE * max(0, n . SUN)) x per-object shade x
texture (seeded value noise on the hit position; window pattern on building facades; lane
markings painted on roads) x scene exposure, blended towards the horizon colour with distance
(fog starts at FOG_START metres); misses get a vertical sky gradient. Sensor noise is added per pixel.
Classes differ in chromaticity, ground classes (fixed normal) also in brightness, so the class of a
pixel can be read from its colour.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
from PIL import Image

from hybridocc.synth.raycast import HIT_GROUND, HIT_PRIM, Hits, PinholeRays, cast, primitive_normals
from hybridocc.synth.scene import (
    BARRIER, BICYCLE, BUS, CAR, CONSTRUCTION_VEHICLE, DRIVEABLE_SURFACE, GROUND_CLASSES, MANMADE, MOTORCYCLE,
    NUM_CLASSES, OTHER_FLAT, PEDESTRIAN, SIDEWALK, TERRAIN, TEXTURE_LEAVES, TEXTURE_WINDOWS, TRAFFIC_CONE,
    TRAILER, TRUCK, VEGETATION, Scene,
)

# RGB base colours (0..255), index = class id; 0 (empty) unused.
PALETTE = np.zeros((NUM_CLASSES, 3), dtype=np.float64)
PALETTE[BARRIER] = (200, 220, 255)
PALETTE[BICYCLE] = (255, 120, 180)
PALETTE[BUS] = (235, 200, 20)
PALETTE[CAR] = (35, 95, 215)
PALETTE[CONSTRUCTION_VEHICLE] = (0, 200, 200)
PALETTE[MOTORCYCLE] = (215, 40, 195)
PALETTE[PEDESTRIAN] = (220, 30, 30)
PALETTE[TRAFFIC_CONE] = (255, 130, 0)
PALETTE[TRAILER] = (0, 150, 140)
PALETTE[TRUCK] = (100, 50, 200)
PALETTE[DRIVEABLE_SURFACE] = (70, 70, 75)
PALETTE[OTHER_FLAT] = (120, 90, 130)
PALETTE[SIDEWALK] = (200, 160, 140)
PALETTE[TERRAIN] = (150, 135, 75)
PALETTE[MANMADE] = (175, 95, 70)
PALETTE[VEGETATION] = (45, 130, 45)
MARKING_COLOUR = np.array([225.0, 225.0, 215.0])
SKY_HORIZON = np.array([200.0, 210.0, 225.0])
SKY_ZENITH = np.array([95.0, 140.0, 205.0])

SUN = np.array([0.35, 0.2, 0.9]) / np.linalg.norm([0.35, 0.2, 0.9])
AMBIENT = 0.45
DIFFUSE = 0.6
FOG_START = 40.0
FOG_SCALE = 120.0
EXPOSURE_JITTER = 0.08
WINDOW_FACTOR = 0.75
SENSOR_NOISE = 2.0
TEXTURE_AMPLITUDE = {DRIVEABLE_SURFACE: 0.05, SIDEWALK: 0.06, TERRAIN: 0.1, OTHER_FLAT: 0.06, VEGETATION: 0.14}
DEFAULT_TEXTURE_AMPLITUDE = 0.06
JPEG_QUALITY = 90


def shading_range(cls: int) -> tuple[float, float]:
    """Bounds of the brightness multiplier a pixel of class ``cls`` can get (before fog/noise):
    ground classes lie flat (one normal), objects have any normal, per-object shade, windows."""
    e0, e1 = 1.0 - EXPOSURE_JITTER, 1.0 + EXPOSURE_JITTER
    if cls in GROUND_CLASSES:
        k = AMBIENT + DIFFUSE * max(0.0, float(SUN[2]))
        a = TEXTURE_AMPLITUDE.get(cls, DEFAULT_TEXTURE_AMPLITUDE)
        return k * e0 * (1 - 1.5 * a), k * e1 * (1 + 1.5 * a)
    return AMBIENT * e0 * 0.55 * WINDOW_FACTOR, (AMBIENT + DIFFUSE) * e1 * 1.2


def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic per-lattice-cell value in [-1, 1)."""
    h = (ix.astype(np.uint64) * np.uint64(0x9E3779B1) + iy.astype(np.uint64) * np.uint64(0x85EBCA77)
         + iz.astype(np.uint64) * np.uint64(0xC2B2AE3D) + np.uint64(seed & 0xFFFFFFFF))
    h ^= h >> np.uint64(15)
    h *= np.uint64(0x2C1B3C6D)
    h ^= h >> np.uint64(12)
    h *= np.uint64(0x297A2D39)
    h ^= h >> np.uint64(15)
    return (h & np.uint64(0xFFFF)).astype(np.float64) / 32768.0 - 1.0


def value_noise(points: np.ndarray, seed: int) -> np.ndarray:
    """points (..., 3) -> noise (...) in about [-1, 1]: blocky lattice noise at 0.25 m and 1.5 m."""
    out = np.zeros(points.shape[:-1])
    for cell, weight, salt in ((0.25, 0.6, 0), (1.5, 0.4, 7919)):
        q = np.floor(points / cell).astype(np.int64)
        out += weight * _hash01(q[..., 0], q[..., 1], q[..., 2], seed + salt)
    return out


@dataclass
class CameraRender:
    """image (H, W, 3) uint8; cls (H, W) uint8 class of the visible surface (0 = sky);
    depth (H, W) distance to it along the ray (inf = sky)."""

    image: np.ndarray
    cls: np.ndarray
    depth: np.ndarray


def _mod(x: np.ndarray, period: float) -> np.ndarray:
    """x mod period in [0, period) (np.mod is slow)."""
    return x - np.floor(x / period) * period


def _window_mask(scene: Scene, prim: np.ndarray, pts: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Facade windows: a 3.0 m x 3.2 m grid of 1.2 m x 1.2 m panes on vertical faces."""
    pr = scene.prims
    yaw = pr.yaw[prim]
    p = pts - pr.center[prim]
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly = c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1]
    nlx = np.abs(c * normals[:, 0] + s * normals[:, 1])
    u = np.where(nlx > 0.5, ly, lx)
    zg = pts[:, 2] - scene.ground_z
    vertical = np.abs(normals[:, 2]) < 0.5
    mu, mz = _mod(u, 3.0), _mod(zg, 3.2)
    return vertical & (mu > 0.9) & (mu < 2.1) & (mz > 1.0) & (mz < 2.2) & (zg > 0.8)


def shade_hits(
    scene: Scene, rays_dirs: np.ndarray, hits: Hits, texture_seed: int, exposure: float
) -> tuple[np.ndarray, np.ndarray]:
    """Colour (H, W, 3) float in 0..255 (before sensor noise) and class (H, W) uint8 of each ray."""
    h, w = hits.t.shape
    colour = np.zeros((h, w, 3))
    cls = np.zeros((h, w), dtype=np.uint8)
    # sky gradient for misses (and the fog colour)
    elev = np.clip(rays_dirs[..., 2], 0.0, 1.0)
    a = np.clip(elev * 2.5, 0.0, 1.0)[..., None]
    colour[:] = (1 - a) * SKY_HORIZON + a * SKY_ZENITH
    # ground
    g = hits.what == HIT_GROUND
    if g.any():
        pts = hits.points[g]
        gcls = scene.layout.ground_class(pts[:, :2])
        k = AMBIENT + DIFFUSE * max(0.0, float(SUN[2]))
        amp = np.array([TEXTURE_AMPLITUDE.get(int(c), DEFAULT_TEXTURE_AMPLITUDE) for c in range(NUM_CLASSES)])
        tex = 1.0 + amp[gcls] * value_noise(pts, texture_seed)
        col = PALETTE[gcls] * (k * tex)[:, None]
        mark = scene.layout.markings(pts[:, :2])
        col[mark] = MARKING_COLOUR * k
        colour[g] = col
        cls[g] = gcls
    # primitives
    m = hits.what == HIT_PRIM
    if m.any():
        pts = hits.points[m]
        prim = hits.prim[m]
        normals = primitive_normals(scene.prims, prim, pts)
        lambert = AMBIENT + DIFFUSE * np.maximum(normals @ SUN, 0.0)
        pcls = scene.prims.cls[prim]
        amp = np.array([TEXTURE_AMPLITUDE.get(int(c), DEFAULT_TEXTURE_AMPLITUDE) for c in range(NUM_CLASSES)])
        tex_kind = scene.prims.texture[prim]
        amp_p = np.where(tex_kind == TEXTURE_LEAVES, np.maximum(amp[pcls], 0.14), amp[pcls])
        tex = 1.0 + amp_p * value_noise(pts, texture_seed + 1)
        win = (tex_kind == TEXTURE_WINDOWS) & _window_mask(scene, prim, pts, normals)
        tex = np.where(win, tex * WINDOW_FACTOR, tex)
        colour[m] = PALETTE[pcls] * (lambert * scene.prims.shade[prim] * tex)[:, None]
        cls[m] = pcls
    hit = g | m
    colour[hit] *= exposure
    # distance fog towards the horizon colour
    fog = np.zeros((h, w))
    fog[hit] = 1.0 - np.exp(-np.maximum(hits.t[hit] - FOG_START, 0.0) / FOG_SCALE)
    colour = (1 - fog[..., None]) * colour + fog[..., None] * SKY_HORIZON
    return colour, cls


def render_camera(scene: Scene, rays: PinholeRays, rng: np.random.Generator, texture_seed: int,
                  exposure: float = 1.0) -> CameraRender:
    """Render one camera. rng draws the sensor noise; texture_seed fixes the surface texture."""
    hits = cast(rays, scene)
    colour, cls = shade_hits(scene, rays.dirs, hits, texture_seed, exposure)
    colour = colour + rng.normal(0.0, SENSOR_NOISE, size=colour.shape)
    image = np.clip(np.rint(colour), 0, 255).astype(np.uint8)
    return CameraRender(image=image, cls=cls, depth=hits.t)


def render_cameras(scene: Scene, rays: list[PinholeRays], rng: np.random.Generator) -> list[CameraRender]:
    """Render every camera of the rig with one scene-wide exposure and texture seed."""
    texture_seed = int(rng.integers(0, 2**31 - 1))
    exposure = float(1.0 + rng.uniform(-EXPOSURE_JITTER, EXPOSURE_JITTER))
    return [render_camera(scene, r, rng, texture_seed, exposure) for r in rays]


def encode_jpeg(image: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """image (H, W, 3) uint8 -> JPEG bytes with fixed settings (4:4:4 chroma, no optimisation),
    so equal pixels give equal bytes."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"encode_jpeg: expected (H, W, 3) uint8, got {image.shape} {image.dtype}")
    buf = io.BytesIO()
    Image.fromarray(image, mode="RGB").save(buf, format="JPEG", quality=quality, subsampling=0, optimize=False)
    return buf.getvalue()
