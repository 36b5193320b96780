"""LiDAR -> per-camera sparse depth maps: real nuScenes key-frame, an independent numpy projection,
scaled pipelines, edge rules (nearest wins, borders, padding, depth range), ego/LiDAR frame equivalence."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from hybridocc.data.augment import prepare_image
from hybridocc.data.lidar_depth import lidar_depth_maps, transform_point_cloud

from tests.helpers.fixtures import KEYFRAME_DIR, KEYFRAME_PKL

CAMS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
MAX_DEPTH = 80.0


@pytest.fixture(scope="module")
def keyframe(fixtures_dir: Path) -> dict:
    """The raw pkl entry (plain pickle of a trusted fixture, independent of our readers) + the points."""
    with open(fixtures_dir / KEYFRAME_PKL, "rb") as fh:
        entry = pickle.load(fh)["data_list"][0]
    lidar_file = fixtures_dir / KEYFRAME_DIR / entry["lidar_points"]["lidar_path"]
    points = np.fromfile(lidar_file, dtype=np.float32).reshape(-1, 5)
    k = {c: np.array(entry["images"][c]["cam2img"], dtype=np.float64) for c in CAMS}
    l2c = {c: np.array(entry["images"][c]["lidar2cam"], dtype=np.float64) for c in CAMS}
    l2i = np.stack([np.block([[k[c], np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]) @ l2c[c] for c in CAMS])
    return {"points": points, "K": k, "lidar2cam": l2c, "lidar2img": l2i,
            "lidar2ego": np.array(entry["lidar_points"]["lidar2ego"], dtype=np.float64)}


def reference_depth(points: np.ndarray, k: np.ndarray, lidar2cam: np.ndarray, hw, max_depth, min_depth=0.1) -> dict:
    """Slow obvious reference: rotate/translate into the camera, pinhole with K, floor, keep the nearest
    point per pixel in a dict {(row, col): depth}."""
    h, w = hw
    out: dict[tuple[int, int], float] = {}
    cam = points[:, :3].astype(np.float64) @ lidar2cam[:3, :3].T + lidar2cam[:3, 3]
    cam = cam[(cam[:, 2] >= min_depth) & (cam[:, 2] <= max_depth)]
    for x, y, z in cam:
        u = (k[0, 0] * x + k[0, 1] * y) / z + k[0, 2]
        v = (k[1, 1] * y) / z + k[1, 2]
        col, row = int(np.floor(u)), int(np.floor(v))
        if 0 <= col < w and 0 <= row < h and z < out.get((row, col), np.inf):
            out[(row, col)] = z
    return out


@pytest.fixture(scope="module")
def full_res(keyframe) -> torch.Tensor:
    return lidar_depth_maps(keyframe["points"], keyframe["lidar2img"], (900, 1600), MAX_DEPTH)


def test_real_keyframe_depth_is_plausible(keyframe, full_res) -> None:
    assert keyframe["points"].shape == (34688, 5)
    assert full_res.shape == (6, 900, 1600) and full_res.dtype == torch.float32
    counts = [int((d > 0).sum()) for d in full_res]
    # measured: 3057 3075 3704 4787 4097 3335 pixels (22,055 in all; 20,113 of the 34,688 points are seen by >= 1 camera)
    assert all(c > 1000 for c in counts), counts
    assert 15_000 < sum(counts) < 34_688
    for d in full_res:
        vals = d[d > 0]
        assert vals.min() >= 0.1 and vals.max() <= MAX_DEPTH
        assert 3.0 < float(vals.median()) < 25.0
    # the ego car body hides nothing this close: no point nearer than 1 m in any camera
    assert float(full_res[full_res > 0].min()) > 1.0


def test_matches_independent_numpy_projection(keyframe, full_res) -> None:
    for n, cam in enumerate(CAMS):
        ref = reference_depth(keyframe["points"], keyframe["K"][cam], keyframe["lidar2cam"][cam], (900, 1600), MAX_DEPTH)
        rows, cols = torch.nonzero(full_res[n] > 0, as_tuple=True)
        got = {(int(r), int(c)): float(full_res[n, r, c]) for r, c in zip(rows, cols)}
        assert set(got) == set(ref), cam
        keys = sorted(ref)
        np.testing.assert_allclose([got[q] for q in keys], [ref[q] for q in keys], rtol=1e-6)


def test_half_resolution_pipeline_is_consistent(keyframe, full_res) -> None:
    """0.5x resize through prepare_image: each half-res pixel holds the minimum of its 2x2 full-res block."""
    img = np.zeros((900, 1600, 3), dtype=np.uint8)
    k_front = keyframe["K"]["CAM_FRONT"]
    out = prepare_image(img, k_front, resize_hw=(450, 800))
    assert out.input_hw == (450, 800)
    np.testing.assert_allclose(out.cam2img[:3, :3], np.diag([0.5, 0.5, 1.0]) @ k_front, atol=1e-12)
    m = out.cam2img @ np.linalg.inv(np.block([[k_front, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]))
    np.testing.assert_allclose(m, np.diag([0.5, 0.5, 1.0, 1.0]), atol=1e-12)  # same pixel map for every camera
    half = lidar_depth_maps(keyframe["points"], m @ keyframe["lidar2img"], (450, 800), MAX_DEPTH)
    full = full_res.clone()
    full[full == 0] = float("inf")
    block_min = -torch.nn.functional.max_pool2d(-full, 2)  # (6, 450, 800)
    expected = torch.where(torch.isinf(block_min), torch.zeros_like(block_min), block_min)
    assert torch.equal(half, expected)
    assert int((half > 0).sum()) < int((full_res > 0).sum())


def test_ego_points_with_ego_matrices_equal_lidar_frame(keyframe, full_res) -> None:
    """Occ3D rule: ego-frame points + (lidar2img @ ego2lidar) give the same maps as LiDAR points + lidar2img."""
    l2e = keyframe["lidar2ego"]
    ego_pts = transform_point_cloud(keyframe["points"], l2e)
    assert not np.allclose(ego_pts[:, :3], keyframe["points"][:, :3], atol=0.5)  # the frames really differ
    ego2img = keyframe["lidar2img"] @ np.linalg.inv(l2e)
    assert torch.equal(lidar_depth_maps(ego_pts, ego2img, (900, 1600), MAX_DEPTH), full_res)


# ------------------------------------------------------------------------------------ edge rules
def _cam_points(uvz: list[tuple[float, float, float]]) -> np.ndarray:
    """Camera-frame points that project (K = identity intrinsics with focal 1) to (u, v) at depth z."""
    return np.array([[u * z, v * z, z] for u, v, z in uvz], dtype=np.float64)


def test_nearest_wins_borders_range_and_padding() -> None:
    eye = np.eye(4)[None]
    pts = _cam_points([
        (2.5, 1.5, 5.0), (2.9, 1.1, 3.0), (2.1, 1.9, 7.0),  # same pixel (1, 2): nearest (3.0) wins
        (0.0, 0.0, 2.0),  # u = v = 0: pixel (0, 0) is inside
        (4.0, 0.5, 2.0),  # u = W: outside
        (0.5, 3.0, 2.0),  # v = H: outside
        (1.5, 1.5, -2.0),  # behind the camera
        (1.5, 2.5, 0.05),  # nearer than min_depth
        (3.5, 2.5, 100.0),  # beyond max_depth
        (3.5, 0.5, 10.0),  # exactly max_depth: kept
    ])
    d = lidar_depth_maps(pts, eye, (3, 4), max_depth=10.0)
    expected = torch.zeros(1, 3, 4)
    expected[0, 1, 2] = 3.0
    expected[0, 0, 0] = 2.0
    expected[0, 0, 3] = 10.0
    assert torch.allclose(d, expected)
    # valid_hw: a padded input (4 x 6) whose content is 3 x 4 drops points in the padding
    pad_pts = _cam_points([(4.5, 0.5, 2.0), (0.5, 3.5, 2.0), (1.5, 1.5, 4.0)])
    d2 = lidar_depth_maps(pad_pts, eye, (4, 6), max_depth=10.0, valid_hw=(3, 4))
    assert d2.shape == (1, 4, 6) and int((d2 > 0).sum()) == 1 and float(d2[0, 1, 1]) == 4.0
    assert int((lidar_depth_maps(pad_pts, eye, (4, 6), max_depth=10.0) > 0).sum()) == 3


def test_extra_feature_columns_ignored_and_bad_input() -> None:
    pts = np.concatenate([_cam_points([(1.5, 1.5, 2.0)]), [[99.0, 7.0]]], axis=1)
    assert float(lidar_depth_maps(pts, np.eye(4)[None], (3, 3), 10.0)[0, 1, 1]) == 2.0
    with pytest.raises(ValueError, match="points"):
        lidar_depth_maps(np.zeros((5, 2)), np.eye(4)[None], (3, 3), 10.0)
    with pytest.raises(ValueError, match="lidar2img"):
        lidar_depth_maps(np.zeros((5, 3)), np.eye(4), (3, 3), 10.0)
    with pytest.raises(ValueError, match="depth range"):
        lidar_depth_maps(np.zeros((5, 3)), np.eye(4)[None], (3, 3), 0.05)
    with pytest.raises(ValueError, match="valid_hw"):
        lidar_depth_maps(np.zeros((5, 3)), np.eye(4)[None], (3, 3), 10.0, valid_hw=(4, 3))
