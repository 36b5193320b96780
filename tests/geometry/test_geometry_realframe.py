"""Geometry on the REAL nuScenes key-frame (mmdet3d demo, v1 pkl + LIDAR_TOP sweep + 6 images) and on the
legacy (mmdet3d v0.x / BEVFormer-style) info pkl: frame conventions, per-camera point shares,
back-projection and an independent numpy projection (fixtures README §1, §3; anchors §1.4, §1.6, §1.11)."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from hybridocc.data.formats import load_infos, read_image_rgb, read_lidar_bin
from hybridocc.geometry import lidar2img_from_legacy, lidar2img_from_v1, project_points, unproject_pixels

from tests.helpers.fixtures import KEYFRAME_PKL

LEGACY_PKL = "mmdetection3d_010cd4ba8/tests/data/nuscenes/nus_info.pkl"
CAMS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
HW = (900, 1600)  # native nuScenes image size (H, W)


@pytest.fixture(scope="module")
def frame(fixtures_dir: Path) -> dict:
    """The key-frame read through hybridocc's readers, plus the raw pkl entry (plain pickle, trusted fixture)."""
    rec = load_infos(fixtures_dir / KEYFRAME_PKL)[0]
    with open(fixtures_dir / KEYFRAME_PKL, "rb") as fh:
        raw = pickle.load(fh)["data_list"][0]
    points = read_lidar_bin(rec.lidar_path)
    l2i = np.stack([lidar2img_from_v1(c.lidar2cam, c.cam_intrinsic) for c in rec.cameras])
    uv, depth, vis = project_points(torch.from_numpy(points[:, :3].astype(np.float64))[None],
                                    torch.from_numpy(l2i)[None], HW)
    return {"rec": rec, "raw": raw, "points": points, "lidar2img": l2i,
            "uv": uv[0].numpy(), "depth": depth[0].numpy(), "visible": vis[0].numpy()}


def test_keyframe_files_and_camera_order(frame: dict) -> None:
    rec = frame["rec"]
    assert rec.camera_names == list(CAMS)
    assert frame["points"].shape == (34688, 5) and frame["points"].dtype == np.float32
    for cam in rec.cameras:
        assert read_image_rgb(cam.image_path).shape == (*HW, 3)
    k = rec.cameras[0].cam_intrinsic
    np.testing.assert_allclose([k[0, 0], k[1, 1], k[0, 2], k[1, 2]], [1266.4172, 1266.4172, 816.2670, 491.5071], atol=1e-3)


def test_lidar2img_equals_raw_pkl_matrices(frame: dict) -> None:
    """lidar2img = [K 0; 0 1] @ lidar2cam built here from the raw lists (the demo pkl has correct lidar2cam)."""
    for i, name in enumerate(CAMS):
        img = frame["raw"]["images"][name]
        k4 = np.eye(4)
        k4[:3, :3] = np.array(img["cam2img"], dtype=np.float64)
        want = k4 @ np.array(img["lidar2cam"], dtype=np.float64)
        np.testing.assert_allclose(frame["lidar2img"][i], want, atol=1e-9)
        np.testing.assert_allclose(frame["rec"].cameras[i].lidar2img, want, atol=1e-9)


def test_lidar_axes_x_right_y_forward(frame: dict) -> None:
    """Ego frame: x forward, y left, z up. lidar2ego's rotation maps LiDAR +y -> ego +x, LiDAR +x -> ego -y."""
    r = frame["rec"].lidar2ego[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-6)
    assert (r @ [0, 1, 0])[0] > 0.99  # lidar forward = ego forward
    assert (r @ [1, 0, 0])[1] < -0.99  # lidar x = ego right
    assert (r @ [0, 0, 1])[2] > 0.99  # both z up
    # the sensor is mounted on the roof, ~1.8 m above the ego origin (rear axle on the ground)
    assert 1.5 < frame["rec"].lidar2ego[2, 3] < 2.2
    # CAM_FRONT's optical axis (camera +z) points along LiDAR +y; its x (image right) along LiDAR +x
    cam2lidar = np.linalg.inv(frame["rec"].cameras[0].lidar2cam)
    assert cam2lidar[:3, 2] @ [0, 1, 0] > 0.99
    assert cam2lidar[:3, 0] @ [1, 0, 0] > 0.99
    assert cam2lidar[:3, 1] @ [0, 0, -1] > 0.99  # image down = LiDAR down


def test_front_camera_sees_only_points_in_front(frame: dict) -> None:
    pts, vis, depth = frame["points"], frame["visible"], frame["depth"]
    front = vis[0]
    assert front.sum() > 1000
    assert (depth[0][front] > 0).all()
    assert (pts[front, 1] > 0).all()  # in front of the car (LiDAR y > 0)
    behind = pts[:, 1] < -5
    assert behind.sum() > 1000 and not (front & behind).any()
    assert (depth[0][behind] < 0).all()  # behind the camera plane, not merely outside the image


def test_each_camera_gets_a_plausible_share_on_the_right_side(frame: dict) -> None:
    pts, vis = frame["points"], frame["visible"]
    counts = vis.sum(1)
    any_cam = vis.any(0)
    print("in-image points per camera", dict(zip(CAMS, counts.tolist())), "any:", int(any_cam.sum()),
          f"({any_cam.mean():.1%} of {len(pts)})")
    assert (counts >= 0.05 * any_cam.sum()).all(), counts
    # six cameras with ~65-70 deg horizontal FOV cover most of the ring, but only ~40 deg vertically: the
    # 32-beam LiDAR's low rings hit the road near the car below the cameras' view, high ones the sky
    assert 0.25 < any_cam.mean() < 0.9
    # overlaps between neighbouring cameras are small
    assert counts.sum() < 1.2 * any_cam.sum()
    med = {name: np.median(pts[vis[i], :2], axis=0) for i, name in enumerate(CAMS)}
    assert med["CAM_FRONT_RIGHT"][0] > 0 and med["CAM_FRONT_RIGHT"][1] > 0
    assert med["CAM_FRONT_LEFT"][0] < 0 and med["CAM_FRONT_LEFT"][1] > 0
    assert med["CAM_BACK"][1] < 0
    assert med["CAM_BACK_LEFT"][0] < 0 and med["CAM_BACK_RIGHT"][0] > 0
    # the ego car itself: no point within 1 m of the LiDAR's vertical axis projects anywhere
    assert not any_cam[np.hypot(pts[:, 0], pts[:, 1]) < 1.0].any()


def test_back_projection_returns_the_points(frame: dict) -> None:
    pts64 = frame["points"][:, :3].astype(np.float64)
    for i in range(len(CAMS)):
        vis = frame["visible"][i]
        pixels = torch.from_numpy(frame["uv"][i][vis] * np.array([HW[1], HW[0]]))
        back = unproject_pixels(pixels, torch.from_numpy(frame["depth"][i][vis]), torch.from_numpy(frame["lidar2img"][i]))
        err = np.abs(back.numpy() - pts64[vis]).max()
        assert err <= 1e-4, (CAMS[i], err)


def test_independent_numpy_projection_agrees(frame: dict) -> None:
    """Rotate/translate with lidar2cam, pinhole with K, divide by z, normalise by (W, H), strict bounds."""
    pts64 = frame["points"][:, :3].astype(np.float64)
    for i, cam in enumerate(frame["rec"].cameras):
        p_cam = pts64 @ cam.lidar2cam[:3, :3].T + cam.lidar2cam[:3, 3]
        z = p_cam[:, 2]
        k = cam.cam_intrinsic
        zc = np.maximum(z, 1e-5)
        u = (k[0, 0] * p_cam[:, 0] / zc + k[0, 1] * p_cam[:, 1] / zc + k[0, 2]) / HW[1]
        v = (k[1, 1] * p_cam[:, 1] / zc + k[1, 2]) / HW[0]
        vis = (z > 1e-5) & (u > 0) & (u < 1) & (v > 0) & (v < 1)
        np.testing.assert_array_equal(frame["visible"][i], vis)
        np.testing.assert_allclose(frame["depth"][i], z, atol=1e-9)
        np.testing.assert_allclose(frame["uv"][i][vis], np.c_[u, v][vis], atol=1e-6)
    # float32 (the network's precision) sees the same points except within a hair of the image border
    uv32, _, vis32 = project_points(torch.from_numpy(frame["points"][:, :3])[None],
                                    torch.from_numpy(frame["lidar2img"]).float()[None], HW)
    uv64 = frame["uv"]
    border = np.minimum(uv64, 1 - uv64).min(-1) < 1e-5
    np.testing.assert_array_equal(vis32[0].numpy()[~border], frame["visible"][~border])
    np.testing.assert_allclose(uv32[0].numpy()[frame["visible"]], uv64[frame["visible"]], atol=2e-5)


def test_legacy_pkl_lidar2img_equals_k_times_inverse_sensor2lidar(fixtures_dir: Path) -> None:
    with open(fixtures_dir / LEGACY_PKL, "rb") as fh:
        infos = pickle.load(fh)["infos"]
    recs = load_infos(fixtures_dir / LEGACY_PKL)
    assert len(recs) == len(infos) == 2
    for info, rec in zip(infos, recs):
        assert rec.camera_names == list(CAMS)
        for i, name in enumerate(CAMS):
            cam = info["cams"][name]
            r = np.asarray(cam["sensor2lidar_rotation"], dtype=np.float64)
            t = np.asarray(cam["sensor2lidar_translation"], dtype=np.float64)
            k = np.asarray(cam["cam_intrinsic"], dtype=np.float64)
            np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)  # a real rotation
            r_inv = np.linalg.inv(r)
            want = np.eye(4)
            want[:3, :4] = k @ np.c_[r_inv, -r_inv @ t]
            np.testing.assert_allclose(lidar2img_from_legacy(r, t, k), want, rtol=1e-12, atol=1e-9)
            np.testing.assert_allclose(rec.lidar2img[i], want, rtol=1e-12, atol=1e-9)
            if name == "CAM_FRONT":  # same rig conventions as the v1 frame: optical axis along LiDAR +y
                assert r[:, 2] @ [0, 1, 0] > 0.99
        # the camera centres (t) sit within ~2 m of the LiDAR: front cameras ahead of it (y > 0), CAM_BACK behind
        ts = np.stack([np.asarray(info["cams"][n]["sensor2lidar_translation"]) for n in CAMS])
        assert (np.linalg.norm(ts, axis=1) < 2.5).all() and (ts[:3, 1] > 0).all() and ts[3, 1] < 0
