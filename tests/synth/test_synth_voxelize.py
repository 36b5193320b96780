"""GT voxelisation and DDA traversal against brute-force references and hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from hybridocc.geometry import VoxelGrid
from hybridocc.synth.generate import SMALL_GRID, SensorSetup, scene_rng
from hybridocc.synth.scene import (
    BOX, CAR, DRIVEABLE_SURFACE, EMPTY, MANMADE, PEDESTRIAN, TERRAIN, GroundLayout, Patch, Primitives, Road, Scene,
    generate_scene,
)
from hybridocc.synth.voxelize import traverse, traverse_reference, voxelize, voxelize_reference

G = -1.84023


@pytest.fixture(scope="module")
def scene():
    return generate_scene(scene_rng(11, "train", 2), SensorSetup.create(SMALL_GRID, (9, 16)).extent, G)


def _box_scene(rows, roads=()):
    a = np.array(rows, dtype=np.float64)
    prims = Primitives(kind=np.full(len(a), BOX, np.int8), cls=a[:, 0].astype(np.uint8), center=a[:, 1:4],
                       size=a[:, 4:7], yaw=a[:, 7], shade=np.ones(len(a)), texture=np.zeros(len(a), np.int8))
    return Scene(ground_z=G, layout=GroundLayout(tuple(roads)), prims=prims)


def test_voxelize_matches_reference_coarse(scene):
    grid = VoxelGrid((-25.6, -25.6, -2.4), (25.6, 25.6, 4.0), (16, 16, 4))
    np.testing.assert_array_equal(voxelize(scene, grid, samples=3), voxelize_reference(scene, grid, samples=3))


def test_voxelize_matches_reference_fine(scene):
    # a 0.4 m window around the first car, with the primitives within 12 m (most lie outside the window)
    car = scene.prims.center[np.flatnonzero(scene.prims.cls == CAR)[0]]
    near = np.linalg.norm(scene.prims.center[:, :2] - car[:2], axis=1) < 12.0
    sub = Scene(ground_z=scene.ground_z, layout=scene.layout, prims=scene.prims.take(near))
    lo = (car[0] - 3.2, car[1] - 3.2, -2.4)
    grid = VoxelGrid(lo, (lo[0] + 6.4, lo[1] + 6.4, 0.8), (16, 16, 8))
    fast = voxelize(sub, grid)
    np.testing.assert_array_equal(fast, voxelize_reference(sub, grid))
    assert (fast == CAR).sum() > 10 and len(sub.prims) > 5


def test_hand_made_boxes():
    grid = VoxelGrid((0.0, 0.0, -2.4), (8.0, 8.0, 0.8), (10, 10, 4))  # 0.8 m voxels, ground in layer 0
    road = Road((4.0, 0.0), np.pi / 2, 0.0, 1, 2.4, 0.0)  # road |x - 4| < 1.2 along y
    s = _box_scene([
        # a building filling x in [0.8, 2.4), y in [0.8, 2.4), from the ground to z = 0.8 exactly
        (MANMADE, 1.6, 1.6, 0.5 * (G + 0.8), 0.8, 0.8, 0.5 * (0.8 - G), 0.0),
        # a pedestrian-sized box inside one voxel (x, y in [5.6, 6.4)), sampled by a few sub-points only
        (PEDESTRIAN, 6.0, 6.0, G + 0.9, 0.15, 0.15, 0.9, 0.0),
    ], roads=[road])
    lab = voxelize(s, grid)
    assert np.all(lab[1:3, 1:3, :] == MANMADE)
    assert lab[7, 7, 0] == PEDESTRIAN and lab[7, 7, 1] == PEDESTRIAN and lab[7, 7, 2] == PEDESTRIAN
    assert lab[7, 7, 3] == 0
    # ground layer elsewhere: road where |x - 4| < 1.2, terrain otherwise; nothing above the ground
    assert lab[5, 0, 0] == DRIVEABLE_SURFACE and lab[0, 9, 0] == TERRAIN
    assert np.count_nonzero(lab[:, :, 1:]) == 2 * 2 * 3 + 2


def test_hollow_building_has_walls_and_no_interior_or_ground():
    """A shell box (a building facade, 0.5 m walls) claims only its walls; its interior, ground layer
    included, stays empty (a Patch of class EMPTY), and the reference agrees."""
    grid = VoxelGrid((0.0, 0.0, -2.4), (8.0, 8.0, 0.8), (10, 10, 4))
    prims = Primitives(kind=np.array([BOX], np.int8), cls=np.array([MANMADE], np.uint8),
                       center=np.array([[4.0, 4.0, 0.5 * (G + 0.8)]]), size=np.array([[2.4, 2.4, 0.5 * (0.8 - G)]]),
                       yaw=np.zeros(1), shade=np.ones(1), texture=np.zeros(1, np.int8), shell=np.array([0.5]))
    hole = Patch((4.0, 4.0), (1.9, 1.9), 0.0, EMPTY)
    s = Scene(ground_z=G, layout=GroundLayout((Road((20.0, 0.0), np.pi / 2, 0.0, 1, 2.4, 0.0),), (hole,)), prims=prims)
    lab = voxelize(s, grid)
    np.testing.assert_array_equal(lab, voxelize_reference(s, grid))
    # outer box x, y in [1.6, 6.4) = voxels 2..7; walls 0.5 m thick -> voxels 2 and 7 only
    assert np.all(lab[2, 2:8, :] == MANMADE) and np.all(lab[7, 2:8, :] == MANMADE)
    assert np.all(lab[2:8, 2, :] == MANMADE) and np.all(lab[2:8, 7, :] == MANMADE)
    assert np.all(lab[3:7, 3:7, :] == 0)  # no interior, no ground inside, no roof
    assert lab[0, 0, 0] == TERRAIN and lab[0, 0, 1] == 0
    # the same box without a shell is solid
    solid = Scene(ground_z=G, layout=s.layout, prims=Primitives(prims.kind, prims.cls, prims.center, prims.size,
                                                                  prims.yaw, prims.shade, prims.texture))
    assert np.all(voxelize(solid, grid)[3:7, 3:7, 1:] == MANMADE)


def test_generated_buildings_are_hollow():
    scene = generate_scene(scene_rng(3, "train", 0), SensorSetup.create(SMALL_GRID, (9, 16)).extent, G, style="urban")
    big = (scene.prims.cls == MANMADE) & (scene.prims.shell > 0)
    assert big.sum() >= 3
    assert any(p.cls == EMPTY for p in scene.layout.patches)
    lab = voxelize(scene, SMALL_GRID)
    i = int(np.flatnonzero(big & (np.abs(scene.prims.center[:, :2]) < 18).all(1)
                           & (scene.prims.size[:, :2] > 2.5).all(1))[0])
    centre = np.floor((scene.prims.center[i] - np.asarray(SMALL_GRID.lo)) / np.asarray(SMALL_GRID.voxel_size))
    ix, iy = int(centre[0]), int(centre[1])
    assert np.all(lab[ix, iy, :] == 0)  # the centre column of a building is empty down to the ground layer


def test_ties_follow_priority_and_majority():
    grid = VoxelGrid((0.0, 0.0, -1.6), (0.8, 0.8, 0.0), (1, 1, 2))  # ground (z=-1.84) below the grid
    half = (0.2, 0.8, 0.8)
    # two boxes covering equal halves of the voxel: the class earlier in CLASS_PRIORITY wins
    tie = _box_scene([(MANMADE, 0.2, 0.4, -0.8, *half, 0.0), (CAR, 0.6, 0.4, -0.8, *half, 0.0)])
    assert np.all(voxelize(tie, grid) == CAR)
    # the car covering more of the voxel wins over the building and vice versa
    more = _box_scene([(MANMADE, 0.1, 0.4, -0.8, 0.1, 0.8, 0.8, 0.0), (CAR, 0.5, 0.4, -0.8, 0.3, 0.8, 0.8, 0.0)])
    assert np.all(voxelize(more, grid) == CAR)
    less = _box_scene([(MANMADE, 0.3, 0.4, -0.8, 0.3, 0.8, 0.8, 0.0), (CAR, 0.7, 0.4, -0.8, 0.1, 0.8, 0.8, 0.0)])
    assert np.all(voxelize(less, grid) == MANMADE)


def test_traverse_matches_reference():
    grid = VoxelGrid((-4.0, -4.0, -2.0), (4.0, 4.0, 2.0), (10, 10, 5))
    rng = np.random.default_rng(3)
    stop = rng.random(grid.shape) < 0.05
    origin = np.array([0.13, -0.21, 0.07])
    dirs = rng.normal(size=(40, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t_end = rng.uniform(0.5, 9.0, size=40)
    for stop_at in (None, stop):
        mask_all = np.zeros(grid.shape, bool)
        for k in range(len(dirs)):
            got = traverse(grid, origin, dirs[k : k + 1], t_end[k : k + 1], stop_at=stop_at)
            ref = traverse_reference(grid, origin, dirs[k], t_end[k], stop_at=stop_at)
            assert set(map(tuple, np.argwhere(got).tolist())) == ref, f"ray {k}"
            mask_all |= got
        np.testing.assert_array_equal(traverse(grid, origin, dirs, t_end, stop_at=stop_at), mask_all)


def test_traverse_from_outside_and_axis_aligned():
    grid = VoxelGrid((0.0, 0.0, 0.0), (4.0, 1.0, 1.0), (4, 1, 1))
    # from outside, along +x: all four voxels; stopping at voxel 2 keeps 0..2
    m = traverse(grid, np.array([-3.0, 0.5, 0.5]), np.array([[1.0, 0.0, 0.0]]), np.array([100.0]))
    assert m[:, 0, 0].tolist() == [True] * 4
    stop = np.zeros(grid.shape, bool)
    stop[2] = True
    m = traverse(grid, np.array([-3.0, 0.5, 0.5]), np.array([[1.0, 0.0, 0.0]]), np.array([100.0]), stop_at=stop)
    assert m[:, 0, 0].tolist() == [True, True, True, False]
    # ends inside voxel 1 (distance 4.5 from x = -3)
    m = traverse(grid, np.array([-3.0, 0.5, 0.5]), np.array([[1.0, 0.0, 0.0]]), np.array([4.5]))
    assert m[:, 0, 0].tolist() == [True, True, False, False]
    # misses the grid
    m = traverse(grid, np.array([-3.0, 5.0, 0.5]), np.array([[1.0, 0.0, 0.0]]), np.array([100.0]))
    assert not m.any()
