"""RayIoU: hand-built grids with hand-computed values, a slow per-ray reference, origin selection, the real
Occ3D labels.npz, merge / state and input errors."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from hybridocc.geometry import VoxelGrid
from hybridocc.metrics.rayiou import (
    NUSCENES_LIDAR_IN_EGO,
    RayIoUMetric,
    cast_rays,
    lidar_pitch_angles,
    lidar_ray_directions,
    scene_ray_origins,
    select_origins,
)

from tests.helpers.fixtures import KEYFRAME_DIR, KEYFRAME_PKL

OCC3D_LABELS = "occ3d_cvpr2023/data/29796060110c4163b07f06eff4af0753/labels.npz"
"""The real Occ3D-nuScenes GT under the fixtures folder (tests/conftest.py ``fixtures_dir``)."""
FOUR_RAYS = dict(pitch=torch.zeros(1), azimuth_step_deg=90.0)
"""Four horizontal rays: +x, +y, -x, -y."""
CAR, TRUCK, FREE = 4, 10, 17


# ------------------------------------------------------------------------------ slow reference
def ref_first_hit(occ: np.ndarray, lo, size, origin, direction):
    """One ray, stepped voxel by voxel in plain Python from the origin's voxel (which must be inside the
    grid) -> (voxel (i, j, k), distance at which the ray leaves it) of the first occupied voxel, or None.
    Crossing ties: z before y before x."""
    n = occ.shape
    v = [int(math.floor((origin[a] - lo[a]) / size[a])) for a in range(3)]
    step = [1 if direction[a] >= 0 else -1 for a in range(3)]
    tmax, tdelta = [], []
    for a in range(3):
        if direction[a] == 0:
            tmax.append(math.inf)
            tdelta.append(math.inf)
        else:
            boundary = lo[a] + (v[a] + (1 if step[a] > 0 else 0)) * size[a]
            tmax.append((boundary - origin[a]) / direction[a])
            tdelta.append(size[a] / abs(direction[a]))
    while all(0 <= v[a] < n[a] for a in range(3)):
        tx, ty, tz = tmax
        axis = (0 if tx < tz else 2) if tx < ty else (1 if ty < tz else 2)
        if occ[v[0], v[1], v[2]]:
            return tuple(v), tmax[axis]
        v[axis] += step[axis]
        tmax[axis] += tdelta[axis]
    return None


def ref_rayiou(preds, gts, origins, grid: VoxelGrid, dirs: np.ndarray, free: int, num_classes: int,
               thresholds=(1.0, 2.0, 4.0), ignore: int = 255) -> dict:
    """RayIoU by looping over every ray of every origin of every sample."""
    lo, size = grid.lo, grid.voxel_size
    gt_cnt = np.zeros(num_classes, np.int64)
    pred_cnt = np.zeros(num_classes, np.int64)
    tp = np.zeros((len(thresholds), num_classes), np.int64)
    for pred, gt, orgs in zip(preds, gts, origins):
        for o in np.asarray(orgs, dtype=np.float64):
            for d in dirs:
                g = ref_first_hit(gt != free, lo, size, o, d)
                if g is None or gt[g[0]] == ignore:
                    continue
                p = ref_first_hit(pred != free, lo, size, o, d)
                gl = int(gt[g[0]])
                pl = free if p is None else int(pred[p[0]])
                gt_cnt[gl] += 1
                pred_cnt[pl] += 1
                for j, thr in enumerate(thresholds):
                    if gl == pl and abs(p[1] - g[1]) < thr:
                        tp[j, gl] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = tp / (gt_cnt + pred_cnt - tp)
    iou = np.delete(iou, free, axis=1)
    out = {"rayiou": float(np.nanmean(iou)) if np.isfinite(iou).any() else math.nan}
    for j, thr in enumerate(thresholds):
        out[f"rayiou@{thr:g}"] = float(np.nanmean(iou[j])) if np.isfinite(iou[j]).any() else math.nan
    return out


def assert_same(got: dict, want: dict) -> None:
    for key, value in want.items():
        if math.isnan(value):
            assert math.isnan(got[key]), key
        else:
            assert got[key] == pytest.approx(value, abs=1e-12), key


# ------------------------------------------------------------------------------- hand-built grids
GRID = VoxelGrid((-10.0, -10.0, -2.0), (10.0, 10.0, 2.0), (20, 20, 4))  # 1 m voxels
ORIGIN = torch.tensor([[0.3, 0.5, 0.5]], dtype=torch.float64)


def empty(grid: VoxelGrid = GRID) -> np.ndarray:
    return np.full(grid.shape, FREE, dtype=np.int64)


def metric(grid: VoxelGrid = GRID, **kw) -> RayIoUMetric:
    return RayIoUMetric(grid, **{**FOUR_RAYS, **kw})


def test_ray_pattern_is_the_lidar_like_one():
    pitch = lidar_pitch_angles()
    assert len(pitch) == 39 and float(pitch[0]) == pytest.approx(-math.pi / 4)
    assert float(pitch[9]) == pytest.approx(math.atan(10) - math.pi / 2)
    assert float(pitch[-2]) < 0.21 <= float(pitch[-1])
    steps = torch.diff(pitch[9:])
    assert torch.allclose(steps, steps[0].expand_as(steps), atol=1e-12)
    d = lidar_ray_directions()
    assert d.shape == (39 * 360, 3) and torch.allclose(d.norm(dim=1), torch.ones(len(d), dtype=torch.float64))
    assert torch.allclose(d[0], torch.tensor([math.sqrt(0.5), 0.0, -math.sqrt(0.5)], dtype=torch.float64))
    assert torch.allclose(d[90, :2] / d[90, :2].norm(), torch.tensor([0.0, 1.0], dtype=torch.float64), atol=1e-12)


def test_wall_at_a_known_distance_scores_one_and_is_hit_where_the_ray_leaves_the_voxel():
    gt = empty()
    gt[15] = CAR  # x in [5, 6): the +x ray leaves the wall's voxel 6 - 0.3 = 5.7 m from the origin
    code = torch.from_numpy((gt != FREE).astype(np.uint8))[None]
    voxel, depth = cast_rays(code, GRID, ORIGIN, torch.tensor([[1.0, 0.0, 0.0]]), num_bits=1)
    assert float(depth[0, 0]) == pytest.approx(5.7, abs=1e-12)
    assert int(voxel[0, 0]) == np.ravel_multi_index((15, 10, 2), GRID.shape)
    m = metric()
    m.update(gt, gt, ORIGIN)
    r = m.compute()
    assert m.num_rays == 1  # the +y, -x, -y rays leave the grid unhit in the GT: dropped
    assert r["rayiou"] == r["rayiou@1"] == r["rayiou@2"] == r["rayiou@4"] == 1.0
    assert r["per_class"]["car"] == {"rayiou@1": 1.0, "rayiou@2": 1.0, "rayiou@4": 1.0}
    assert math.isnan(r["per_class"]["truck"]["rayiou@1"]) and "free" not in r["per_class"]
    assert set(r) == {"rayiou", "rayiou@1", "rayiou@2", "rayiou@4", "per_class"}


def test_wall_one_voxel_nearer_fails_at_1m_strictly():
    gt, pred = empty(), empty()
    gt[15] = CAR
    pred[14] = CAR  # depth 4.7 vs 5.7: |error| = 1.0, not < 1
    m = metric()
    m.update(pred, gt, ORIGIN)
    r = m.compute()
    assert (r["rayiou@1"], r["rayiou@2"], r["rayiou@4"]) == (0.0, 1.0, 1.0)
    assert r["rayiou"] == pytest.approx(2 / 3)


def test_class_mismatch_scores_zero_for_both_classes():
    gt, pred = empty(), empty()
    gt[15] = CAR
    pred[15] = TRUCK
    m = metric()
    m.update(pred, gt, ORIGIN)
    r = m.compute()
    assert r["rayiou"] == 0.0 and r["rayiou@1"] == 0.0
    assert r["per_class"]["car"]["rayiou@4"] == 0.0  # 0 / (1 + 0 - 0)
    assert r["per_class"]["truck"]["rayiou@4"] == 0.0  # 0 / (0 + 1 - 0): a false positive
    assert math.isnan(r["per_class"]["bus"]["rayiou@4"])


def test_depth_error_of_1_5_m_passes_at_2_and_4_but_not_1():
    grid = VoxelGrid((-8.0, -8.0, -2.0), (8.0, 8.0, 2.0), (32, 32, 8))  # 0.5 m voxels
    gt, pred = empty(grid), empty(grid)
    gt[26] = CAR  # x in [5.0, 5.5): depth 5.5 - 0.3 = 5.2
    pred[29] = CAR  # x in [6.5, 7.0): depth 6.7
    m = metric(grid)
    m.update(pred, gt, ORIGIN)
    r = m.compute()
    assert (r["rayiou@1"], r["rayiou@2"], r["rayiou@4"]) == (0.0, 1.0, 1.0)
    assert r["rayiou"] == pytest.approx(2 / 3)
    assert_same(r, ref_rayiou([pred], [gt], [ORIGIN.numpy()], grid, m.dirs.numpy(), FREE, 18))


def test_empty_ground_truth_ray_is_dropped_and_a_missed_hit_is_a_false_negative():
    gt, pred = empty(), empty()
    gt[15] = CAR
    pred[15] = CAR
    pred[2] = TRUCK  # on the -x ray, where the GT has nothing: that ray is not scored, so no false positive
    m = metric()
    m.update(pred, gt, ORIGIN)
    assert m.num_rays == 1 and m.compute()["rayiou"] == 1.0
    assert math.isnan(m.compute()["per_class"]["truck"]["rayiou@1"])
    gt[:, 18] = TRUCK  # +y ray: GT truck at y in [8, 9); the prediction misses it (class free)
    m.reset()
    m.update(pred, gt, ORIGIN)
    r = m.compute()
    assert m.num_rays == 2
    assert r["per_class"]["car"]["rayiou@1"] == 1.0 and r["per_class"]["truck"]["rayiou@1"] == 0.0
    assert r["rayiou"] == 0.5


def test_origin_outside_the_grid_starts_where_the_ray_enters():
    gt = empty()
    gt[15] = CAR
    m = metric()
    m.update(gt, gt, torch.tensor([[-14.7, 0.5, 0.5]]))  # +x enters at x = -10; wall left at 6: 20.7 m
    assert m.num_rays == 1 and m.compute()["rayiou"] == 1.0
    voxel, depth = cast_rays(torch.from_numpy((gt != FREE).astype(np.uint8))[None], GRID,
                             torch.tensor([[-14.7, 0.5, 0.5], [-14.7, 0.5, 5.0]]),
                             torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), num_bits=1)
    assert float(depth[0, 0]) == pytest.approx(20.7) and int(voxel[0, 1]) == -1 and math.isnan(depth[0, 1])


def test_ignore_voxels_block_rays_and_drop_them():
    gt, pred = empty(), empty()
    gt[15] = CAR
    gt[5] = 255  # -x ray: the GT hit is an ignore voxel -> not scored
    pred[15] = CAR
    pred[5] = TRUCK
    m = metric()
    m.update(pred, gt, ORIGIN)
    assert m.num_rays == 1 and m.compute()["rayiou"] == 1.0


# ------------------------------------------------------------------------- vectorised == reference
def random_case(rng: np.random.Generator, grid: VoxelGrid, batch: int, classes: int, free: int):
    labels = rng.integers(0, classes, size=(batch, *grid.shape))
    occupied = rng.random((batch, *grid.shape)) < 0.12
    gt = np.where(occupied, labels, free)
    flip = rng.random(gt.shape) < 0.15  # the prediction: the GT with some voxels changed
    pred = np.where(flip, np.where(rng.random(gt.shape) < 0.5, free, rng.integers(0, classes, gt.shape)), gt)
    lo, hi = np.asarray(grid.lo), np.asarray(grid.hi)
    origins = [lo + (hi - lo) * rng.uniform(0.05, 0.95, size=(int(rng.integers(1, 4)), 3)) for _ in range(batch)]
    return pred, gt, origins


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vectorised_equals_the_reference_on_random_grids(seed):
    rng = np.random.default_rng(seed)
    grid = VoxelGrid((-3.2, -2.6, -1.0), (3.3, 1.8, 0.8), (13, 11, 6))  # anisotropic voxels (0.5, 0.4, 0.3)
    pred, gt, origins = random_case(rng, grid, 2, 6, 5)
    kw = dict(num_classes=6, free_index=5, class_names=[f"c{i}" for i in range(6)], azimuth_step_deg=10.0)
    m = RayIoUMetric(grid, max_rays=700, **kw)  # several ray chunks
    m.update(torch.from_numpy(pred), torch.from_numpy(gt), [torch.from_numpy(o) for o in origins])
    want = ref_rayiou(pred, gt, origins, grid, m.dirs.numpy(), 5, 6)
    assert m.num_rays > 500
    assert_same(m.compute(), want)
    assert 0.0 < want["rayiou"] < 1.0
    one = RayIoUMetric(grid, **kw)  # sample by sample gives the same counts
    for b in range(2):
        one.update(pred[b], gt[b], origins[b])
    assert torch.equal(one.tp_count, m.tp_count) and torch.equal(one.pred_count, m.pred_count)


def test_cast_rays_matches_the_reference_hit_by_hit():
    rng = np.random.default_rng(7)
    grid = VoxelGrid((-2.0, -2.0, -1.0), (2.0, 2.0, 1.0), (10, 10, 5))
    occ = rng.random(grid.shape) < 0.05
    origins = rng.uniform(-1.9, 1.9, size=(300, 3)) * np.array([1, 1, 0.5])
    dirs = rng.normal(size=(300, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dirs[:20, 1] = 0.0  # rays parallel to a plane
    dirs[:20] /= np.linalg.norm(dirs[:20], axis=1, keepdims=True)
    voxel, depth = cast_rays(torch.from_numpy(occ.astype(np.uint8))[None], grid, torch.from_numpy(origins),
                             torch.from_numpy(dirs), num_bits=1)
    hits = 0
    for i in range(300):
        ref = ref_first_hit(occ, grid.lo, grid.voxel_size, origins[i], dirs[i])
        if ref is None:
            assert int(voxel[0, i]) == -1
        else:
            hits += 1
            assert int(voxel[0, i]) == np.ravel_multi_index(ref[0], grid.shape)
            assert float(depth[0, i]) == pytest.approx(ref[1], abs=1e-12)
    assert 50 < hits < 300


# ----------------------------------------------------------------------------------- real Occ3D
@pytest.fixture(scope="module")
def occ3d_semantics(fixtures_dir: Path) -> np.ndarray:
    return np.load(fixtures_dir / OCC3D_LABELS)["semantics"].astype(np.int64)


LIDAR = torch.tensor([NUSCENES_LIDAR_IN_EGO], dtype=torch.float64)


def test_real_occ3d_labels_against_themselves_score_one(occ3d_semantics):
    m = RayIoUMetric()
    m.update(occ3d_semantics, occ3d_semantics, LIDAR)
    r = m.compute()
    assert m.num_rays > 5000
    assert r["rayiou"] == 1.0 and r["rayiou@1"] == 1.0
    present = set(np.unique(occ3d_semantics)) - {FREE}
    for c, name in enumerate(m.class_names[:FREE]):
        value = r["per_class"][name]["rayiou@1"]
        assert value == 1.0 if c in present else (math.isnan(value) or c not in present), name


def test_real_occ3d_labels_against_a_shifted_copy_match_the_reference(occ3d_semantics):
    shifted = np.full_like(occ3d_semantics, FREE)
    shifted[2:, 1:] = occ3d_semantics[:-2, :-1]  # 0.8 m along x, 0.4 m along y
    m = RayIoUMetric(azimuth_step_deg=4.0)
    m.update(shifted, occ3d_semantics, LIDAR)
    want = ref_rayiou([shifted], [occ3d_semantics], [LIDAR.numpy()], VoxelGrid((-40.0, -40.0, -1.0),
                      (40.0, 40.0, 5.4), (200, 200, 16)), m.dirs.numpy(), FREE, 18)
    assert_same(m.compute(), want)
    assert 0.2 < want["rayiou@1"] < want["rayiou@2"] < want["rayiou@4"] < 1.0


# --------------------------------------------------------------------------------------- origins
def test_select_origins_keeps_those_within_39_m_and_at_most_8_spread_over_the_scene():
    xs = np.arange(-45.0, 46.0, 5.0)  # -45 .. 45: -35 .. 35 are within 39 m (15 of them)
    pos = np.stack([xs, np.zeros_like(xs), np.full_like(xs, 1.8)], 1)
    out = select_origins(pos, VoxelGrid((-40.0, -40.0, -1.0), (40.0, 40.0, 5.4), (200, 200, 16)))
    kept = xs[np.abs(xs) < 39]
    assert len(kept) == 15
    want = kept[[0, 2, 4, 6, 8, 10, 12, 14]]  # round(linspace(0, 14, 8)) = 0, 2, 4, 6, 8, 10, 12, 14
    assert out.shape == (8, 3) and np.allclose(out[:, 0].numpy(), want)
    edge = select_origins(np.array([[39.0, 0, 0], [-38.99, 38.99, 0], [0, -39.0, 0]]),
                          VoxelGrid((-40.0, -40.0, -1.0), (40.0, 40.0, 5.4), (200, 200, 16)))
    assert edge.shape == (1, 3)  # strictly inside: 39 m itself is out


@dataclass
class Rec:
    token: str
    timestamp: float
    lidar2ego: np.ndarray
    ego2global: np.ndarray | None = None
    scene: str = ""
    lidar_path: str = "x.bin"


def pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = [x, y, 0.0]
    return m


def test_scene_origins_are_the_lidar_positions_of_the_scene_frames_in_the_current_ego_frame():
    l2e = np.eye(4)
    l2e[:3, 3] = [1.0, 0.0, 1.8]
    recs = [Rec("b", 2.0, l2e, pose(110.0, 50.0, 90.0), "s"), Rec("a", 1.0, l2e, pose(100.0, 50.0, 90.0), "s"),
            Rec("far", 3.0, l2e, pose(100.0, 150.0, 0.0), "s"), Rec("alone", 0.0, l2e)]
    grid = VoxelGrid((-40.0, -40.0, -1.0), (40.0, 40.0, 5.4), (200, 200, 16))
    out, how = scene_ray_origins(recs, grid, "ego")
    # frame a (ego at (100, 50) facing +y): its own LiDAR at (1, 0, 1.8); b's LiDAR is at global (110, 51)
    # -> 10 m to a's right (-y) and 1 m ahead; "far" is 100 m away: not kept
    assert np.allclose(out["a"].numpy(), [[1.0, 0.0, 1.8], [1.0, -10.0, 1.8]])
    assert np.allclose(out["b"].numpy(), [[1.0, 10.0, 1.8], [1.0, 0.0, 1.8]])
    assert np.allclose(out["alone"].numpy(), [[1.0, 0.0, 1.8]])
    assert how.startswith("scene ego poses (3 of 4 samples")
    no_lidar = Rec("j", 0.0, np.eye(4), lidar_path="")  # annotations.json records: nuScenes LiDAR mount
    out, how = scene_ray_origins([no_lidar], grid, "ego")
    assert how == "current frame" and np.allclose(out["j"].numpy(), [NUSCENES_LIDAR_IN_EGO])
    out, how = scene_ray_origins([Rec("k", 0.0, l2e)], grid, "lidar")
    assert how == "current frame" and np.allclose(out["k"].numpy(), 0.0)


# ------------------------------------------------------------------------------ state and errors
def test_merge_state_and_reset():
    rng = np.random.default_rng(3)
    grid = VoxelGrid((-3.2, -2.6, -1.0), (3.3, 1.8, 0.8), (13, 11, 6))
    pred, gt, origins = random_case(rng, grid, 2, 6, 5)
    kw = dict(num_classes=6, free_index=5, azimuth_step_deg=15.0)
    whole, a, b = RayIoUMetric(grid, **kw), RayIoUMetric(grid, **kw), RayIoUMetric(grid, **kw)
    whole.update(pred, gt, origins)
    a.update(pred[0], gt[0], origins[0])
    b.update(pred[1], gt[1], origins[1])
    merged = RayIoUMetric(grid, **kw)
    merged.load_state(a.state())
    merged.merge(b).all_reduce()  # all_reduce: no process group, a no-op
    for key in ("gt_count", "pred_count", "tp_count"):
        assert torch.equal(getattr(merged, key), getattr(whole, key)), key
    assert_same(merged.compute(), {k: v for k, v in whole.compute().items() if k != "per_class"})
    whole.reset()
    assert whole.num_rays == 0 and math.isnan(whole.compute()["rayiou"])
    with pytest.raises(ValueError, match="merge"):
        RayIoUMetric(grid, **{**kw, "thresholds": (1.0, 2.0)}).merge(a)
    with pytest.raises(ValueError, match="thresholds"):
        RayIoUMetric(grid, **{**kw, "azimuth_step_deg": 15.0, "thresholds": (0.5,)}).load_state(a.state())


def test_bad_inputs_name_the_argument():
    m = metric()
    gt = empty()
    with pytest.raises(ValueError, match="pred: expected an integer"):
        m.update(gt.astype(np.float32), gt, ORIGIN)
    with pytest.raises(ValueError, match=r"pred: expected \(B, 20, 20, 4\)"):
        m.update(gt[:10], gt[:10], ORIGIN)
    with pytest.raises(ValueError, match="shape"):
        m.update(gt, gt[None].repeat(2, 0), ORIGIN)
    with pytest.raises(ValueError, match="pred holds label 18"):
        m.update(np.full_like(gt, 18), gt, ORIGIN)
    with pytest.raises(ValueError, match="target holds label 30"):
        m.update(gt, np.full_like(gt, 30), ORIGIN)
    with pytest.raises(ValueError, match=r"origins of sample 0: expected \(T, 3\)"):
        m.update(gt, gt, torch.zeros(0, 3))
    with pytest.raises(ValueError, match="origins of sample 0: expected finite"):
        m.update(gt, gt, torch.tensor([[math.nan, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="one .* per sample"):
        m.update(gt[None].repeat(2, 0), gt[None].repeat(2, 0), [ORIGIN])
    with pytest.raises(ValueError, match="free_index"):
        RayIoUMetric(GRID, free_index=18)
    with pytest.raises(ValueError, match="class_names"):
        RayIoUMetric(GRID, num_classes=3, free_index=0, class_names=["a", "b"])
    with pytest.raises(ValueError, match="grid"):
        RayIoUMetric(object())
    assert m.num_rays == 0  # nothing was added by the failed updates


def test_exact_crossing_ties_step_z_then_y_then_x():
    grid = VoxelGrid((0.0, 0.0, 0.0), (4.0, 4.0, 4.0), (4, 4, 4))
    occ = np.zeros(grid.shape, dtype=np.uint8)
    occ[1, 0, 0] = occ[0, 1, 0] = occ[0, 0, 1] = 1
    s = math.sqrt(0.5)
    voxel, depth = cast_rays(torch.from_numpy(occ)[None], grid, torch.full((2, 3), 0.5, dtype=torch.float64),
                             torch.tensor([[s, s, 0.0], [0.0, s, s]], dtype=torch.float64), num_bits=1)
    # x/y tie: y steps first, so (0, 1, 0) is the hit; y/z tie: z first -> (0, 0, 1); both are passed with
    # zero length, left at 0.5 / s
    assert voxel[0].tolist() == [np.ravel_multi_index((0, 1, 0), grid.shape), np.ravel_multi_index((0, 0, 1), grid.shape)]
    assert torch.allclose(depth[0], torch.full((2,), 0.5 / s, dtype=torch.float64))
    for i, d in enumerate(([s, s, 0.0], [0.0, s, s])):
        assert ref_first_hit(occ, grid.lo, grid.voxel_size, [0.5] * 3, d)[0] == np.unravel_index(int(voxel[0, i]), grid.shape)


def test_infos_ego_poses_and_scene_round_trip_and_feed_the_origins(tmp_path):
    from hybridocc.data.formats import SampleRecord, load_infos, write_legacy_infos

    l2e = np.eye(4)
    l2e[:3, 3] = [0.9, 0.0, 1.8]
    recs = [SampleRecord(f"t{i}", f"l{i}.bin", "", lidar2ego=l2e, timestamp=float(i), ego2global=pose(5.0 * i, 0.0, 0.0),
                         scene="sc") for i in range(3)]
    write_legacy_infos(tmp_path / "infos.pkl", recs)
    back = load_infos(tmp_path / "infos.pkl")
    assert [r.scene for r in back] == ["sc"] * 3 and np.allclose(back[2].ego2global, recs[2].ego2global)
    origins, how = scene_ray_origins(back, VoxelGrid((-40.0, -40.0, -1.0), (40.0, 40.0, 5.4), (200, 200, 16)))
    assert how == "scene ego poses"
    assert np.allclose(origins["t1"].numpy(), [[-4.1, 0, 1.8], [0.9, 0, 1.8], [5.9, 0, 1.8]])


def test_the_scene_comes_from_the_occ3d_gt_path_when_the_infos_do_not_state_it(tmp_path):
    from hybridocc.data.formats import SampleRecord, load_infos, write_legacy_infos

    recs = [SampleRecord(t, "l.bin", f"gts/scene-0007/{t}/labels.npz", lidar2ego=np.eye(4), ego2global=np.eye(4))
            for t in ("aa", "bb")]
    write_legacy_infos(tmp_path / "infos.pkl", recs)
    assert [r.scene for r in load_infos(tmp_path / "infos.pkl")] == ["scene-0007"] * 2


def test_eval_on_a_real_occ3d_frame_casts_from_the_scene_poses(fixtures_dir, tmp_path):
    """evaluate_model on the real key-frame (cameras of the nuScenes demo, GT the real labels.npz): an oracle
    scores RayIoU 1 from the frame's own LiDAR (its scene has one frame here), an all-free model 0."""
    from torch import nn

    from hybridocc.config import load_config
    from hybridocc.data.datasets import Occ3DDataset
    from hybridocc.data.formats import load_infos, write_legacy_infos
    from hybridocc.engine.evaluate import evaluate_model
    from hybridocc.model.outputs import HybridOccOutput, LevelOutput, dense_prediction

    (rec,) = load_infos(fixtures_dir / KEYFRAME_PKL, fixtures_dir / KEYFRAME_DIR)
    rec.occ_path, rec.scene = str(fixtures_dir / OCC3D_LABELS), "scene-0061"
    write_legacy_infos(tmp_path / "occ3d_infos_val.pkl", [rec])
    cams = ("CAM_FRONT", "CAM_BACK")
    data = Occ3DDataset(tmp_path / "occ3d_infos_val.pkl", cameras=cams, load_lidar=False, resize_mode="width_crop")
    cfg = load_config("occ3d", overrides=["data.num_workers=0", "data.cameras=[CAM_FRONT, CAM_BACK]"])
    grid = VoxelGrid(tuple(cfg.data.grid.lo), tuple(cfg.data.grid.hi), tuple(cfg.data.grid.shape))

    class Answer(nn.Module):
        def __init__(self, answer):
            super().__init__()
            self.answer, self.anchor = answer, nn.Parameter(torch.zeros(()))

        def forward(self, batch):
            logits = nn.functional.one_hot(self.answer(batch), 18).permute(0, 4, 1, 2, 3).float()
            return HybridOccOutput(levels=[LevelOutput()] * 3 + [LevelOutput(prediction=dense_prediction(logits, grid))])

    res = evaluate_model(Answer(lambda b: b.voxels), data, cfg, progress=False)["rayiou"]
    assert res["rayiou"] == 1.0 and res["origins"] == "scene ego poses" and res["num_rays"] > 5000
    direct = RayIoUMetric()
    semantics = np.load(rec.occ_path)["semantics"].astype(np.int64)
    direct.update(semantics, semantics, torch.from_numpy(rec.lidar2ego[:3, 3].copy())[None])
    assert res["num_rays"] == direct.num_rays  # the origin is this frame's LiDAR, lidar2ego's translation
    free = evaluate_model(Answer(lambda b: torch.zeros_like(b.voxels)), data, cfg, progress=False)["rayiou"]
    assert free["rayiou"] == 0.0 and free["num_rays"] == res["num_rays"]
