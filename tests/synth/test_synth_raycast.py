"""Ray-primitive intersections against hand-computed values and a slow marching reference; the culled
z-buffer against the all-pairs reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hybridocc.synth.generate import SMALL_GRID, SensorSetup, scene_rng
from hybridocc.synth.lidar import LidarSpec
from hybridocc.synth.raycast import (
    HIT_GROUND, HIT_PRIM, PinholeRays, cast, cast_reference, primitive_normals, ray_box, ray_cylinder, ray_ground,
    ray_primitive, ray_sphere,
)
from hybridocc.synth.rig import nuscenes_rig
from hybridocc.synth.scene import BOX, CYLINDER, SPHERE, Primitives, generate_scene


def _prims(rows):
    a = np.array(rows, dtype=np.float64)
    return Primitives(kind=a[:, 0].astype(np.int8), cls=np.full(len(a), 4, np.uint8), center=a[:, 1:4],
                      size=a[:, 4:7], yaw=a[:, 7], shade=np.ones(len(a)), texture=np.zeros(len(a), np.int8))


def test_hand_computed_hits():
    o = np.zeros(3)
    d = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    np.testing.assert_allclose(ray_box(o, d, np.array([0.0, 10.0, 0.0]), np.array([1.0, 1.0, 1.0]), 0.0), [9, np.inf, np.inf])
    # a box rotated by 45 deg presents its edge: the entry is at distance 10 - sqrt(2)
    t = ray_box(o, d[:1], np.array([0.0, 10.0, 0.0]), np.array([1.0, 1.0, 1.0]), math.pi / 4)
    assert t[0] == pytest.approx(10 - math.sqrt(2))
    np.testing.assert_allclose(ray_cylinder(o, d, np.array([5.0, 0.0, 0.0]), 1.0, 1.0), [np.inf, 4.0, np.inf])
    # straight down onto the top cap
    down = np.array([[0.0, 0.0, -1.0]])
    assert ray_cylinder(o, down, np.array([0.2, 0.0, -3.0]), 0.5, 1.0)[0] == pytest.approx(2.0)
    np.testing.assert_allclose(ray_sphere(o, d, np.array([0.0, -7.0, 0.0]), 2.0), [np.inf, np.inf, 5.0])
    assert ray_ground(o, down, -1.84)[0] == pytest.approx(1.84)
    assert ray_ground(o, d[:1], -1.84)[0] == np.inf


def _march(prims, i, origin, direction, t_max=40.0, step=1e-3):
    ts = np.arange(step, t_max, step)
    inside = prims.sdf(i, origin + ts[:, None] * direction) < 0
    return ts[np.argmax(inside)] if inside.any() else np.inf


def test_intersections_match_marching_reference():
    rng = np.random.default_rng(0)
    prims = _prims([
        (BOX, 3.0, 8.0, 0.5, 2.0, 1.0, 1.5, 0.7),
        (CYLINDER, -4.0, 6.0, 0.0, 0.6, 0.6, 1.2, 0.0),
        (SPHERE, 1.0, -7.0, 1.0, 2.5, 2.5, 2.5, 0.0),
    ])
    origin = np.array([0.2, -0.1, 0.3])
    checked = 0
    for i in range(len(prims)):
        target = prims.center[i] + rng.uniform(-1.5, 1.5, size=(40, 3))
        dirs = target - origin
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        t = ray_primitive(prims, i, origin, dirs)
        for k in range(len(dirs)):
            ref = _march(prims, i, origin, dirs[k])
            if np.isinf(ref):
                assert np.isinf(t[k])
            else:
                assert t[k] == pytest.approx(ref, abs=2e-3)
                checked += 1
    assert checked > 60


def test_shell_box_casts_like_the_solid_box_from_below_its_top():
    """Ray casting treats a hollow (shell) building as solid: from a sensor below its top, the first
    surface a marching ray meets in the shell's SDF is the solid box's entry point."""
    rng = np.random.default_rng(1)
    a = np.array([(BOX, 3.0, 9.0, 1.5, 4.0, 2.5, 2.5, 0.4)])
    prims = Primitives(kind=a[:, 0].astype(np.int8), cls=np.full(1, 15, np.uint8), center=a[:, 1:4],
                       size=a[:, 4:7], yaw=a[:, 7], shade=np.ones(1), texture=np.zeros(1, np.int8),
                       shell=np.array([0.5]))
    origin = np.array([0.2, -0.1, 0.3])  # below the top (z = 4.0)
    target = prims.center[0] + rng.uniform(-3.0, 3.0, size=(40, 3))
    dirs = target - origin
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t = ray_primitive(prims, 0, origin, dirs)
    hits = 0
    for k in range(len(dirs)):
        ref = _march(prims, 0, origin, dirs[k])
        if np.isinf(t[k]):
            assert np.isinf(ref)
        else:
            assert ref == pytest.approx(t[k], abs=2e-3)
            hits += 1
    assert hits > 20


def test_normals_are_sdf_gradients():
    prims = _prims([(BOX, 3.0, 8.0, 0.5, 2.0, 1.0, 1.5, 0.7), (CYLINDER, -4.0, 6.0, 0.0, 0.6, 0.6, 1.2, 0.0),
                    (SPHERE, 1.0, -7.0, 1.0, 2.5, 2.5, 2.5, 0.0)])
    rng = np.random.default_rng(1)
    origin = np.zeros(3)
    for i in range(3):
        dirs = prims.center[i] + rng.uniform(-0.8, 0.8, size=(30, 3)) * prims.size[i] - origin
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        t = ray_primitive(prims, i, origin, dirs)
        ok = np.isfinite(t)
        pts = origin + t[ok, None] * dirs[ok]
        n = primitive_normals(prims, np.full(len(pts), i), pts)
        eps = 1e-5
        grad = np.stack([(prims.sdf(i, pts + eps * e) - prims.sdf(i, pts - eps * e)) / (2 * eps) for e in np.eye(3)], 1)
        np.testing.assert_allclose(n, grad, atol=1e-3)
        assert np.all(np.sum(n * dirs[ok], axis=1) < 0)  # facing the camera


@pytest.fixture(scope="module")
def scene():
    return generate_scene(scene_rng(5, "train", 0), SensorSetup.create(SMALL_GRID, (9, 16)).extent, -1.84023)


def test_culled_cast_equals_reference_cameras(scene):
    rig = nuscenes_rig()
    for m in rig.lidar2img((45, 80)):
        rays = PinholeRays.from_lidar2img(m, (45, 80))
        fast, ref = cast(rays, scene), cast_reference(rays, scene)
        np.testing.assert_array_equal(fast.what, ref.what)
        np.testing.assert_array_equal(fast.prim, ref.prim)
        np.testing.assert_array_equal(fast.t, ref.t)
        assert (fast.what == HIT_PRIM).any() and (fast.what == HIT_GROUND).any()


def test_culled_cast_equals_reference_lidar(scene):
    rays = LidarSpec(num_azimuths=360).rays()
    fast, ref = cast(rays, scene, max_t=70.0), cast_reference(rays, scene, max_t=70.0)
    np.testing.assert_array_equal(fast.prim, ref.prim)
    np.testing.assert_array_equal(fast.t, ref.t)
    assert (fast.what == HIT_PRIM).mean() > 0.05


def test_pixel_rays_go_through_pixel_centres():
    rig = nuscenes_rig()
    m = rig.lidar2img((90, 160))[1]
    rays = PinholeRays.from_lidar2img(m, (90, 160))
    pts = rays.origin + 7.0 * rays.dirs[[0, 40, 89], [0, 100, 159]]
    uvw = (m @ np.concatenate([pts, np.ones((3, 1))], 1).T).T
    np.testing.assert_allclose(uvw[:, :2] / uvw[:, 2:3], [[0.5, 0.5], [100.5, 40.5], [159.5, 89.5]], atol=1e-9)
