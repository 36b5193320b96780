"""The committed rig equals the real nuScenes key-frame's calibration; intrinsics scale correctly."""

from __future__ import annotations

import numpy as np
import pytest

from hybridocc.data.batch import CAMERA_ORDER
from hybridocc.geometry import lidar2img_from_v1
from hybridocc.synth.rig import nuscenes_rig, rig_from_v1_infos

from tests.helpers.fixtures import KEYFRAME_PKL



@pytest.fixture(scope="module")
def fixture_rig(fixtures_dir):
    return rig_from_v1_infos(fixtures_dir / KEYFRAME_PKL)


def test_committed_rig_equals_fixture(fixture_rig):
    rig = nuscenes_rig()
    assert rig.names == tuple(CAMERA_ORDER) == fixture_rig.names
    np.testing.assert_array_equal(rig.lidar2cam, fixture_rig.lidar2cam)
    np.testing.assert_array_equal(rig.cam2img, fixture_rig.cam2img)
    np.testing.assert_array_equal(rig.lidar2ego, fixture_rig.lidar2ego)


def test_fixture_facts():
    rig = nuscenes_rig()
    # README: CAM_FRONT fx = fy = 1266.4172, cx = 816.2670, cy = 491.5071
    np.testing.assert_allclose(rig.cam2img[0], [[1266.4172, 0, 816.2670], [0, 1266.4172, 491.5071], [0, 0, 1]], atol=1e-4)
    # LiDAR ~1.84 m above the ego origin (on the ground): the ground plane is z = -1.84 in the LiDAR frame
    assert rig.ground_z == pytest.approx(-1.8402, abs=1e-4)
    # LiDAR frame: y forward -> CAM_FRONT looks along +y, CAM_BACK along -y, all cameras near the roof
    fwd = rig.lidar2cam[:, 2, :3]  # camera z axis expressed in the LiDAR frame
    assert fwd[0] @ np.array([0, 1, 0]) > 0.99
    assert fwd[3] @ np.array([0, -1, 0]) > 0.99
    assert np.all(np.abs(rig.camera_centres()) < 1.1)


def test_camera_heights_and_fields_of_view_are_the_real_rigs(fixture_rig, fixtures_dir):
    """The synthetic cameras sit where the real ones do (their cam2ego heights above the ego origin on the
    ground, ~1.5 m; the flat synthetic ground ignores the LiDAR's 1.4 deg tilt, hence 3 cm) and keep the
    real horizontal / vertical fields of view at the rendered size."""
    from hybridocc.data.formats import safe_load_pickle

    rig = nuscenes_rig()
    height = rig.camera_centres()[:, 2] - rig.ground_z
    images = safe_load_pickle(fixtures_dir / KEYFRAME_PKL)["data_list"][0]["images"]
    real = np.array([images[n]["cam2ego"][2][3] for n in CAMERA_ORDER])
    np.testing.assert_allclose(height, real, atol=0.03)
    assert np.all((height > 1.4) & (height < 1.7))

    def fov(k, hw):
        return (2 * np.degrees(np.arctan(0.5 * hw[1] / k[:, 0, 0])), 2 * np.degrees(np.arctan(0.5 * hw[0] / k[:, 1, 1])))

    h_real, v_real = fov(fixture_rig.cam2img, (900, 1600))
    h_small, v_small = fov(rig.intrinsics((90, 160)), (90, 160))
    np.testing.assert_allclose(h_small, h_real, atol=1e-9)
    np.testing.assert_allclose(v_small, v_real, atol=1e-9)
    assert h_real[0] == pytest.approx(64.6, abs=0.1) and h_real[3] == pytest.approx(89.4, abs=0.2)  # CAM_BACK wider


def test_scaled_intrinsics_follow_pixel_edges():
    rig = nuscenes_rig()
    small = rig.intrinsics((90, 160))
    np.testing.assert_allclose(small[:, :2, :3], rig.cam2img[:, :2, :3] * 0.1)
    # a point projecting to the right image border of the original lands on the small image's border
    p_cam = np.linalg.inv(rig.cam2img[0]) @ np.array([1600.0, 900.0, 1.0])
    uvw = small[0] @ p_cam
    np.testing.assert_allclose(uvw[:2] / uvw[2], [160.0, 90.0], atol=1e-9)
    # non-uniform sizes scale each axis separately
    k = rig.intrinsics((100, 160))[0]
    assert k[0, 0] == pytest.approx(rig.cam2img[0, 0, 0] * 0.1)
    assert k[1, 1] == pytest.approx(rig.cam2img[0, 1, 1] / 9.0)
    l2i = rig.lidar2img((90, 160))
    for c in range(6):
        np.testing.assert_allclose(l2i[c], lidar2img_from_v1(rig.lidar2cam[c], small[c]))


def test_bad_image_size():
    with pytest.raises(ValueError, match="image_hw"):
        nuscenes_rig().intrinsics((0, 160))
