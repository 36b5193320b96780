"""nuScenes info pkls (legacy + mmdet3d v1) on the real fixtures, round trip, path resolution, bad input."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from hybridocc.data.batch import CAMERA_ORDER
from hybridocc.data.formats import (
    FormatError,
    SampleRecord,
    CameraRecord,
    ego2lidar_from_lidar2ego,
    load_infos,
    pose_matrix,
    read_image_rgb,
    read_lidar_bin,
    rotation_to_quaternion,
    safe_load_pickle,
    write_legacy_infos,
)

from tests.helpers.fixtures import KEYFRAME_DIR, KEYFRAME_PKL, SAMPLES_LOG

LEGACY_PKL = "mmdetection3d_010cd4ba8/tests/data/nuscenes/nus_info.pkl"
V1_TEST_PKL = "mmdetection3d/tests/data/nuscenes/nus_info.pkl"


@pytest.fixture(scope="module")
def demo(fixtures_dir: Path) -> SampleRecord:
    (rec,) = load_infos(fixtures_dir / KEYFRAME_PKL)
    return rec


@pytest.fixture(scope="module")
def legacy_raw(fixtures_dir: Path) -> dict:
    with open(fixtures_dir / LEGACY_PKL, "rb") as fh:  # trusted fixture: plain pickle, independent of our loader
        return pickle.load(fh)


# ------------------------------------------------------------------------------ v1 (demo scene)
def test_v1_demo_cameras_intrinsics_and_paths(demo: SampleRecord, fixtures_dir: Path) -> None:
    assert demo.token == "ca9a282c9e77460f8360f564131a8af5"
    assert demo.camera_names == list(CAMERA_ORDER)
    k = demo.cameras[0].cam_intrinsic
    assert k.dtype == np.float64 and k.shape == (3, 3)
    np.testing.assert_allclose([k[0, 0], k[1, 1], k[0, 2], k[1, 2]], [1266.4172, 1266.4172, 816.2670, 491.5071], atol=1e-4)
    jpgs = sorted((fixtures_dir / KEYFRAME_DIR).glob("*.jpg"))
    assert len(jpgs) == 6
    assert sorted(Path(c.image_path).resolve() for c in demo.cameras) == [p.resolve() for p in jpgs]
    for cam in demo.cameras:
        assert f"__{cam.name}__" in Path(cam.image_path).name
    assert demo.timestamp == pytest.approx(1532402927.647951)


def test_v1_demo_images_and_lidar_load(demo: SampleRecord) -> None:
    for cam in demo.cameras:
        img = read_image_rgb(cam.image_path)
        assert img.shape == (900, 1600, 3) and img.dtype == np.uint8
    pts = read_lidar_bin(demo.lidar_path)
    assert pts.shape == (34688, 5) and pts.dtype == np.float32
    assert pts[:, 3].min() >= 0 and pts[:, 3].max() <= 255
    ring = pts[:, 4]
    assert np.all(ring == np.round(ring)) and ring.min() == 0 and ring.max() == 31


def test_v1_demo_extrinsics_physically_plausible(demo: SampleRecord) -> None:
    """nuScenes LIDAR_TOP: x right, y forward, z up; cameras OpenCV (z forward)."""
    axis = {c.name: c.lidar2cam[2, :3] for c in demo.cameras}  # camera optical axis in LiDAR coordinates
    np.testing.assert_allclose(axis["CAM_FRONT"], [0, 1, 0], atol=0.03)
    np.testing.assert_allclose(axis["CAM_BACK"], [0, -1, 0], atol=0.03)
    for c in demo.cameras:
        r = c.lidar2cam[:3, :3]
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)
        assert c.lidar2cam[3].tolist() == [0, 0, 0, 1]
    # LiDAR points well inside CAM_FRONT's field of view (half-angles from fx: 32.3 deg x 19.6 deg) must
    # project inside the 1600 x 900 image.
    pts = read_lidar_bin(demo.lidar_path)[:, :3].astype(np.float64)
    cam = demo.cameras[0]
    p_cam = (cam.lidar2cam @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]
    ang_x = np.degrees(np.arctan2(p_cam[:, 0], p_cam[:, 2]))
    ang_y = np.degrees(np.arctan2(p_cam[:, 1], p_cam[:, 2]))
    core = (p_cam[:, 2] > 1) & (np.abs(ang_x) < 28) & (np.abs(ang_y) < 16)
    assert core.sum() > 1000
    uvd = (cam.lidar2img @ np.c_[pts, np.ones(len(pts))].T).T
    u, v = uvd[core, 0] / uvd[core, 2], uvd[core, 1] / uvd[core, 2]
    assert np.all((u > 0) & (u < 1600) & (v > 0) & (v < 900))


def test_v1_demo_lidar2ego(demo: SampleRecord) -> None:
    l2e = demo.lidar2ego
    assert l2e.shape == (4, 4) and l2e.dtype == np.float64
    np.testing.assert_allclose(l2e[:3, 3], [0.943713, 0.0, 1.84023], atol=1e-5)
    np.testing.assert_allclose(ego2lidar_from_lidar2ego(l2e) @ l2e, np.eye(4), atol=1e-6)


def test_v1_pre_2110_lidar2cam_detected_and_fixed(fixtures_dir: Path) -> None:
    """mmdet3d's tests/data v1 pkl was converted before PR #2110 (wrong lidar2cam translation). The same two
    samples exist in the legacy pkl, whose sensor2lidar fields are correct: the fixed v1 must match them."""
    with pytest.raises(FormatError, match="PR #2110") as err:
        load_infos(fixtures_dir / V1_TEST_PKL)
    assert "nus_info.pkl" in str(err.value)
    fixed = load_infos(fixtures_dir / V1_TEST_PKL, fix_v1_lidar2cam=True)
    legacy = load_infos(fixtures_dir / LEGACY_PKL)
    assert [r.token for r in fixed] == [r.token for r in legacy]
    for a, b in zip(fixed, legacy):
        np.testing.assert_allclose(a.lidar2img, b.lidar2img, atol=1e-3)  # v1 stores float32 values
        np.testing.assert_allclose(a.lidar2ego, b.lidar2ego, atol=1e-6)
        assert a.timestamp == pytest.approx(b.timestamp, abs=1e-6)


# ------------------------------------------------------------------------------------ legacy
def test_legacy_fixture_structure(fixtures_dir: Path) -> None:
    recs = load_infos(fixtures_dir / LEGACY_PKL)
    assert len(recs) == 2
    assert recs[0].token == "fd8420396768425eabec9bdddf7e64b6"
    assert recs[0].timestamp == pytest.approx(1533201470.448696)
    for rec in recs:
        assert rec.camera_names == list(CAMERA_ORDER)
        assert rec.occ_path == ""
        for cam in rec.cameras:
            assert cam.lidar2cam.dtype == np.float64 and cam.cam_intrinsic.dtype == np.float64
            r = cam.lidar2cam[:3, :3]
            np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
            assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-9)
        # './data/nuscenes/...' paths are kept (BEVFormer convention: relative to the repo root)
        assert rec.cameras[0].image_path.startswith("data/nuscenes/samples/CAM_FRONT/")


def test_legacy_lidar2img_matches_independent_construction(fixtures_dir: Path, legacy_raw: dict) -> None:
    """Row-vector construction as in SurroundOcc's get_data_info (anchors §1.4), from the raw pickle."""
    recs = load_infos(fixtures_dir / LEGACY_PKL)
    for info, rec in zip(legacy_raw["infos"], recs):
        for cam in rec.cameras:
            c = info["cams"][cam.name]
            l2c_r = np.linalg.inv(c["sensor2lidar_rotation"])
            l2c_t = c["sensor2lidar_translation"] @ l2c_r.T
            rt = np.eye(4)
            rt[:3, :3] = l2c_r.T
            rt[3, :3] = -l2c_t
            viewpad = np.eye(4)
            viewpad[:3, :3] = c["cam_intrinsic"]
            expected = viewpad @ rt.T
            np.testing.assert_allclose(cam.lidar2img, expected, rtol=1e-12, atol=1e-9)
            np.testing.assert_allclose(cam.lidar2cam, rt.T, atol=1e-12)


def test_legacy_lidar2cam_equals_pose_chain(fixtures_dir: Path, legacy_raw: dict) -> None:
    """sensor2lidar was computed by the nuScenes converter through ego/global poses (quaternions, wxyz):
    lidar2cam must equal inv(cam2ego) inv(ego2global_cam) ego2global_lidar lidar2ego."""
    recs = load_infos(fixtures_dir / LEGACY_PKL)
    for info, rec in zip(legacy_raw["infos"], recs):
        l2e = pose_matrix(info["lidar2ego_translation"], info["lidar2ego_rotation"])
        np.testing.assert_allclose(rec.lidar2ego, l2e, atol=1e-12)
        e2g = pose_matrix(info["ego2global_translation"], info["ego2global_rotation"])
        for cam in rec.cameras:
            c = info["cams"][cam.name]
            c2e = pose_matrix(c["sensor2ego_translation"], c["sensor2ego_rotation"])
            ce2g = pose_matrix(c["ego2global_translation"], c["ego2global_rotation"])
            chain = np.linalg.inv(c2e) @ np.linalg.inv(ce2g) @ e2g @ l2e
            np.testing.assert_allclose(cam.lidar2cam, chain, atol=1e-9)


def test_legacy_paths_with_data_root(fixtures_dir: Path) -> None:
    recs = load_infos(fixtures_dir / LEGACY_PKL, data_root=fixtures_dir / "mmdetection3d")
    # lidar_path 'tests/data/nuscenes/samples/...' exists under the mmdetection3d fixture folder
    assert read_lidar_bin(recs[0].lidar_path).shape == (100, 5)
    # './data/nuscenes/samples/CAM_FRONT/x.jpg' -> <data_root>/samples/CAM_FRONT/x.jpg (prefix stripped)
    assert recs[0].cameras[0].image_path == str(
        fixtures_dir / f"mmdetection3d/samples/CAM_FRONT/{SAMPLES_LOG}__CAM_FRONT__1533201470412460.jpg"
    )


def test_pose_matrix_and_quaternion() -> None:
    # 90 deg about z: (w, x, y, z) = (cos 45, 0, 0, sin 45) maps x -> y
    m = pose_matrix([1, 2, 3], [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(m @ [1, 0, 0, 1], [1, 3, 3, 1], atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        np.testing.assert_allclose(rotation_to_quaternion(pose_matrix([0, 0, 0], q)[:3, :3]), q, atol=1e-12)
    with pytest.raises(FormatError, match="unit norm"):
        pose_matrix([0, 0, 0], [2, 0, 0, 0])


# -------------------------------------------------------------------------------- round trip
def test_write_legacy_round_trip(fixtures_dir: Path, tmp_path: Path) -> None:
    src = load_infos(fixtures_dir / LEGACY_PKL, data_root=fixtures_dir / "mmdetection3d")
    src[0].occ_path = str(tmp_path / "occ" / "a.npy")  # need not exist
    out = tmp_path / "infos" / "train.pkl"
    write_legacy_infos(out, src, metadata={"version": "v1.0-test"})
    raw = safe_load_pickle(out)
    assert raw["metadata"]["version"] == "v1.0-test"
    info = raw["infos"][0]
    assert info["occ_path"] == os.path.join("..", "occ", "a.npy")
    assert not os.path.isabs(info["lidar_path"]) and not os.path.isabs(info["cams"]["CAM_FRONT"]["data_path"])
    cam = info["cams"]["CAM_FRONT"]
    for key, shape in (("cam_intrinsic", (3, 3)), ("sensor2lidar_rotation", (3, 3)), ("sensor2lidar_translation", (3,))):
        assert isinstance(cam[key], np.ndarray) and cam[key].shape == shape and cam[key].dtype == np.float64
    assert cam["type"] == "CAM_FRONT" and len(info["lidar2ego_rotation"]) == 4
    back = load_infos(out)
    assert len(back) == len(src)
    for a, b in zip(src, back):
        assert (a.token, a.camera_names) == (b.token, b.camera_names)
        assert a.timestamp == b.timestamp
        assert os.path.normpath(a.lidar_path) == b.lidar_path and os.path.normpath(a.occ_path) == os.path.normpath(b.occ_path)
        np.testing.assert_allclose(a.lidar2ego, b.lidar2ego, atol=1e-12)
        for ca, cb in zip(a.cameras, b.cameras):
            assert os.path.normpath(ca.image_path) == cb.image_path
            np.testing.assert_allclose(ca.lidar2cam, cb.lidar2cam, atol=1e-12)
            np.testing.assert_allclose(ca.cam_intrinsic, cb.cam_intrinsic, atol=0)
    assert read_lidar_bin(back[0].lidar_path).shape == (100, 5)
    # with data_root the stored relative paths are joined to it instead
    moved = load_infos(out, data_root="/elsewhere")
    assert moved[0].occ_path == os.path.normpath("/elsewhere/../occ/a.npy")


def test_write_legacy_subset_of_cameras_keeps_order(tmp_path: Path) -> None:
    k = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
    cams = [CameraRecord(n, str(tmp_path / f"{n}.jpg"), k, np.eye(4)) for n in ("CAM_BACK", "CAM_FRONT")]
    write_legacy_infos(tmp_path / "i.pkl", [SampleRecord("t", "", "", cams, None, 1.5)])
    (rec,) = load_infos(tmp_path / "i.pkl")
    assert rec.camera_names == ["CAM_FRONT", "CAM_BACK"] and rec.lidar2ego is None and rec.timestamp == 1.5
    assert rec.lidar_path == "" and rec.cameras[0].image_path == str(tmp_path / "CAM_FRONT.jpg")


def test_occ3d_occ_gt_path_and_bare_list(tmp_path: Path) -> None:
    info = {
        "token": "x", "lidar_path": "l.bin", "occ_gt_path": "gts/scene-1/x/labels.npz", "timestamp": 2_000_000,
        "cams": {"CAM_FRONT": {"data_path": "f.jpg", "cam_intrinsic": np.eye(3), "lidar2cam": np.eye(4)}},
    }
    (tmp_path / "bare.pkl").write_bytes(pickle.dumps([info], protocol=2))
    (rec,) = load_infos(tmp_path / "bare.pkl")
    assert rec.occ_path == str(tmp_path / "gts/scene-1/x/labels.npz")
    assert rec.cameras[0].image_path == str(tmp_path / "f.jpg") and rec.timestamp == 2.0
    (rec,) = load_infos(tmp_path / "bare.pkl", data_root=tmp_path / "root", occ_root="/occ3d")
    assert rec.occ_path == "/occ3d/gts/scene-1/x/labels.npz" and rec.lidar_path == str(tmp_path / "root/l.bin")


# ------------------------------------------------------------------------------------- errors
def _dump(tmp_path: Path, obj, name: str = "bad.pkl") -> Path:
    p = tmp_path / name
    p.write_bytes(pickle.dumps(obj, protocol=4))
    return p


def test_pkl_with_neither_layout(tmp_path: Path) -> None:
    p = _dump(tmp_path, {"samples": [], "version": 1})
    with pytest.raises(FormatError) as err:
        load_infos(p)
    msg = str(err.value)
    assert str(p) in msg and "'samples'" in msg and "'version'" in msg and "data_list" in msg
    with pytest.raises(FormatError, match="bad2.pkl.*top-level keys found: a int"):
        load_infos(_dump(tmp_path, 3, "bad2.pkl"))


def test_missing_and_malformed_fields(tmp_path: Path) -> None:
    cam = {"data_path": "f.jpg", "sensor2lidar_rotation": np.eye(3), "sensor2lidar_translation": np.zeros(3)}
    p = _dump(tmp_path, {"infos": [{"token": "a", "cams": {"CAM_FRONT": cam}}], "metadata": {}})
    with pytest.raises(FormatError) as err:
        load_infos(p)
    assert str(p) in str(err.value) and "infos[0].cams[CAM_FRONT]" in str(err.value) and "cam_intrinsic" in str(err.value)
    cam["cam_intrinsic"] = np.eye(2)
    p = _dump(tmp_path, {"infos": [{"token": "a", "cams": {"CAM_FRONT": cam}}], "metadata": {}})
    with pytest.raises(FormatError, match=r"cam_intrinsic: expected shape \(3, 3\), got \(2, 2\)"):
        load_infos(p)
    cam["cam_intrinsic"] = np.eye(3)
    cam["sensor2lidar_translation"] = np.array([0.0, np.nan, 0.0])
    p = _dump(tmp_path, {"infos": [{"token": "a", "cams": {"CAM_FRONT": cam}}], "metadata": {}})
    with pytest.raises(FormatError, match="bad.pkl.*sensor2lidar_translation: contains non-finite"):
        load_infos(p)
    v1 = {"metainfo": {}, "data_list": [{"token": "b", "images": {"CAM_FRONT": {"img_path": "x.jpg", "cam2img": np.eye(3).tolist(),
                                                                         "lidar2cam": np.eye(3).tolist()}}}]}
    with pytest.raises(FormatError, match=r"bad.pkl.*data_list\[0\].images\[CAM_FRONT\].lidar2cam: expected shape \(4, 4\)"):
        load_infos(_dump(tmp_path, v1))


def test_missing_pkl() -> None:
    with pytest.raises(FileNotFoundError, match="nope.pkl"):
        load_infos("/nonexistent/nope.pkl")
