"""Camera geometry against independent numpy arithmetic: projection, visibility, back-projection, rays,
image transforms, lidar2img builders and the SceneRF spherical mapping (anchors §1.4, §1.6, §3.2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hybridocc.geometry import (
    DEPTH_EPS,
    CameraViews,
    SphericalMapping,
    direction_angles,
    image_transform_matrix,
    intrinsic_4x4,
    lidar2cam_from_sensor2lidar,
    lidar2img_from_legacy,
    lidar2img_from_v1,
    pixel_rays,
    project_points,
    transform_points,
    unproject_pixels,
)

# Real nuScenes CAM_FRONT intrinsics of the mmdet3d demo key-frame (fixtures README §1), 1600 x 900.
FRONT_K = np.array([[1266.4172, 0.0, 816.2670], [0.0, 1266.4172, 491.5071], [0.0, 0.0, 1.0]])
FRONT_HW = (900, 1600)


# ------------------------------------------------------------------------------ reference helpers
def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def random_camera(rng: np.random.Generator, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """-> (K (3, 3), lidar2cam (4, 4), lidar2img (4, 4)) with a plausible pinhole and a random pose."""
    h, w = hw
    f = rng.uniform(0.5, 1.5) * w
    k = np.array([[f, 0, w / 2 + rng.uniform(-0.1, 0.1) * w], [0, f * rng.uniform(0.9, 1.1), h / 2 + rng.uniform(-0.1, 0.1) * h],
                  [0, 0, 1]])
    e = np.eye(4)
    e[:3, :3] = random_rotation(rng)
    e[:3, 3] = rng.uniform(-2, 2, size=3)
    k4 = np.eye(4)
    k4[:3, :3] = k
    return k, e, k4 @ e


def numpy_project(points: np.ndarray, lidar2img: np.ndarray, hw: tuple[int, int], eps: float = 1e-5):
    """Written from the SurroundOcc rule (anchors §1.6), one point at a time. points (P, 3)."""
    h, w = hw
    uv, depth, vis = [], [], []
    for p in points:
        c = lidar2img @ np.array([p[0], p[1], p[2], 1.0])
        d = c[2]
        u = c[0] / max(d, eps) / w
        v = c[1] / max(d, eps) / h
        uv.append((u, v))
        depth.append(d)
        vis.append(bool(d > eps and 0 < u < 1 and 0 < v < 1))
    return np.array(uv), np.array(depth), np.array(vis)


# ------------------------------------------------------------------------------------- projection
def test_project_points_matches_numpy_on_random_cameras() -> None:
    rng = np.random.default_rng(0)
    hw = (96, 160)
    b, n, p = 2, 3, 400
    pts = rng.uniform(-20, 20, size=(b, p, 3))
    mats = np.stack([np.stack([random_camera(rng, hw)[2] for _ in range(n)]) for _ in range(b)])
    uv, depth, vis = project_points(torch.from_numpy(pts), torch.from_numpy(mats), hw)
    assert uv.shape == (b, n, p, 2) and depth.shape == (b, n, p) and vis.shape == (b, n, p)
    assert uv.dtype == torch.float64
    for bi in range(b):
        for ni in range(n):
            ruv, rd, rvis = numpy_project(pts[bi], mats[bi, ni], hw)
            np.testing.assert_allclose(depth[bi, ni].numpy(), rd, rtol=1e-12, atol=1e-9)
            np.testing.assert_array_equal(vis[bi, ni].numpy(), rvis)
            np.testing.assert_allclose(uv[bi, ni].numpy()[rvis], ruv[rvis], rtol=1e-9, atol=1e-9)
    frac = vis.double().mean().item()
    assert 0.02 < frac < 0.6, frac  # the test exercises both visible and invisible points
    # float32 input: computed in float32, same answer to float32 precision
    uv32, d32, vis32 = project_points(torch.from_numpy(pts).float(), torch.from_numpy(mats).float(), hw)
    assert uv32.dtype == torch.float32
    near_edge = (np.minimum(uv.numpy(), 1 - uv.numpy()).min(-1) < 1e-4) | (np.abs(depth.numpy()) < 1e-3)
    np.testing.assert_array_equal(vis32.numpy()[~near_edge], vis.numpy()[~near_edge])
    np.testing.assert_allclose(uv32.numpy()[vis.numpy()], uv.numpy()[vis.numpy()], atol=1e-4)


def test_project_points_broadcasts_a_batch_of_one() -> None:
    rng = np.random.default_rng(1)
    mat = torch.from_numpy(random_camera(rng, (32, 32))[2])[None, None]
    pts = torch.from_numpy(rng.uniform(-5, 5, size=(3, 10, 3)))
    uv, _, vis = project_points(pts, mat, (32, 32))
    assert uv.shape == (3, 1, 10, 2)
    for i in range(3):
        ruv, _, rvis = numpy_project(pts[i].numpy(), mat[0, 0].numpy(), (32, 32))
        np.testing.assert_array_equal(vis[i, 0].numpy(), rvis)


def test_visibility_rule_depth_eps_and_strict_borders() -> None:
    """Camera = K with identity pose: point (x, y, z) lands at pixel (64 x / z + 32, 64 y / z + 16)."""
    k = intrinsic_4x4(np.array([[64.0, 0, 32.0], [0, 64.0, 16.0], [0, 0, 1]]))
    hw = (32, 64)  # H, W
    cases = {
        # (x, y, z): visible?
        (0.0, 0.0, 2.0): True,  # principal point
        (-1.0, 0.0, 2.0): False,  # u = 0 exactly: strict
        (1.0, 0.0, 2.0): False,  # u = 64 = W: strict
        (0.0, -0.5, 2.0): False,  # v = 0 exactly
        (0.0, 0.5, 2.0): False,  # v = 32 = H
        (-0.984375, -0.484375, 2.0): True,  # u = v = 0.5 px: inside
        (0.0, 0.0, 1e-6): False,  # depth below eps
        (0.0, 0.0, 2 * DEPTH_EPS): True,
        (0.0, 0.0, -2.0): False,  # behind: the pixel would be inside, depth decides
        (0.1, 0.1, -2.0): False,
        (float("nan"), 0.0, 2.0): False,
        (0.0, 0.0, float("inf")): False,
    }
    pts = torch.tensor(list(cases), dtype=torch.float64)[None]
    uv, depth, vis = project_points(pts, torch.from_numpy(k)[None, None], hw)
    assert vis[0, 0].tolist() == list(cases.values())
    np.testing.assert_allclose(uv[0, 0, :6].numpy(), [[0.5, 0.5], [0, 0.5], [1, 0.5], [0.5, 0], [0.5, 1], [0.5 / 64, 0.5 / 32]])
    assert depth[0, 0, 0].item() == 2.0


# ------------------------------------------------------------------------- back-projection, rays
def test_unproject_of_projection_returns_the_points() -> None:
    rng = np.random.default_rng(2)
    hw = (90, 160)
    _, l2c, l2i = random_camera(rng, hw)
    # points in front of the camera: sample in camera space, map to the grid frame with the inverse pose
    cam = np.concatenate([rng.uniform(-10, 10, (300, 2)), rng.uniform(0.5, 50, (300, 1))], -1)
    pts = (np.linalg.inv(l2c) @ np.c_[cam, np.ones(300)].T).T[:, :3]
    uv, depth, _ = project_points(torch.from_numpy(pts)[None], torch.from_numpy(l2i)[None, None], hw)
    pixels = uv[0, 0] * torch.tensor([hw[1], hw[0]], dtype=torch.float64)
    back = unproject_pixels(pixels, depth[0, 0], torch.from_numpy(l2i))
    np.testing.assert_allclose(back.numpy(), pts, atol=1e-9)


def test_pixel_rays_depth_steps_and_reprojection() -> None:
    rng = np.random.default_rng(3)
    hw = (90, 160)
    cams = [random_camera(rng, hw) for _ in range(2)]
    l2i = torch.from_numpy(np.stack([c[2] for c in cams]))[None]  # (1, 2, 4, 4)
    pixels = torch.from_numpy(rng.uniform(0, 1, (1, 2, 7, 2)) * np.array([hw[1], hw[0]]))
    rays = pixel_rays(pixels, l2i)
    assert rays.origins.shape == (1, 2, 7, 3) and rays.directions.shape == (1, 2, 7, 3)
    # the origin is the camera centre: lidar2cam maps it to (0, 0, 0)
    for i, (_, l2c, _) in enumerate(cams):
        centre = -l2c[:3, :3].T @ l2c[:3, 3]
        np.testing.assert_allclose(rays.origins[0, i].numpy(), np.broadcast_to(centre, (7, 3)), atol=1e-9)
    t = torch.tensor([0.5, 1.0, 3.0, 42.0], dtype=torch.float64)
    pts = rays.at(t.expand(1, 2, 7, 4))  # (1, 2, 7, 4, 3)
    for i in range(2):
        uv, depth, _ = project_points(pts[0, i].reshape(1, -1, 3), l2i[:, i:i + 1], hw)
        np.testing.assert_allclose(depth.reshape(7, 4).numpy(), np.broadcast_to(t.numpy(), (7, 4)), atol=1e-9)
        px = (uv[0, 0] * torch.tensor([hw[1], hw[0]], dtype=torch.float64)).reshape(7, 4, 2)
        np.testing.assert_allclose(px.numpy(), pixels[0, i, :, None].expand(7, 4, 2).numpy(), atol=1e-7)


# ----------------------------------------------------------------------------- image transforms
@pytest.mark.parametrize("depth", [1.0, 7.5, 40.0])
def test_image_transform_matrix_resize_crop_flip_hand_arithmetic(depth: float) -> None:
    """Occ3D-style 900x1600 -> resize 0.44 (396x704) -> crop top 140 (256x704) -> flip, at any depth."""
    k = intrinsic_4x4(FRONT_K)
    pix = np.array([[100.0, 450.0], [800.0, 450.0], [1599.0, 899.0], [3.25, 320.0]])
    cam_pts = np.c_[(pix[:, 0] - FRONT_K[0, 2]) / FRONT_K[0, 0] * depth,
                    (pix[:, 1] - FRONT_K[1, 2]) / FRONT_K[1, 1] * depth, np.full(len(pix), depth)]
    pts = torch.from_numpy(cam_pts)[None]

    def pixels(m: np.ndarray, hw) -> np.ndarray:
        uv, d, _ = project_points(pts, torch.from_numpy(m @ k)[None, None], hw)
        np.testing.assert_allclose(d[0, 0].numpy(), depth)  # transforms never change depth
        return uv[0, 0].numpy() * np.array([hw[1], hw[0]])

    np.testing.assert_allclose(pixels(np.eye(4), (900, 1600)), pix, atol=1e-9)
    resized = pixels(image_transform_matrix(scale=(0.44, 0.44)), (396, 704))
    np.testing.assert_allclose(resized, pix * 0.44, atol=1e-9)
    cropped = pixels(image_transform_matrix(scale=(0.44, 0.44), crop=(0.0, 140.0)), (256, 704))
    np.testing.assert_allclose(cropped, np.c_[pix[:, 0] * 0.44, pix[:, 1] * 0.44 - 140.0], atol=1e-9)
    flipped = pixels(image_transform_matrix(scale=(0.44, 0.44), crop=(0.0, 140.0), flip_width=704), (256, 704))
    np.testing.assert_allclose(flipped, np.c_[704.0 - pix[:, 0] * 0.44, pix[:, 1] * 0.44 - 140.0], atol=1e-9)
    # e.g. pixel (100, 450): 44 -> flipped 660; v = 198 - 140 = 58
    np.testing.assert_allclose(flipped[0], [660.0, 58.0], atol=1e-9)
    # anisotropic scale and a crop on both axes
    m = image_transform_matrix(scale=(0.5, 0.25), crop=(10.0, 20.0))
    np.testing.assert_allclose(pixels(m, (200, 790)), np.c_[pix[:, 0] * 0.5 - 10, pix[:, 1] * 0.25 - 20], atol=1e-9)


def test_flip_is_an_involution_and_pixel_centres_mirror() -> None:
    w = 704
    f = image_transform_matrix(flip_width=w)
    np.testing.assert_allclose(f @ f, np.eye(4), atol=1e-12)
    # the centre of pixel column j (j + 0.5) maps to the centre of column W - 1 - j
    for j in (0, 5, 703):
        x = f @ np.array([j + 0.5, 0.0, 1.0, 1.0])
        assert x[0] == pytest.approx(w - 1 - j + 0.5)


# ------------------------------------------------------------------------------- lidar2img builders
def test_legacy_and_v1_builders_agree_and_equal_k_times_inverse_pose() -> None:
    rng = np.random.default_rng(4)
    for _ in range(5):
        r, t = random_rotation(rng), rng.uniform(-2, 2, 3)
        sensor2lidar = np.eye(4)
        sensor2lidar[:3, :3], sensor2lidar[:3, 3] = r, t  # p_lidar = R p_cam + t
        lidar2cam = np.linalg.inv(sensor2lidar)
        k = random_camera(rng, (900, 1600))[0]
        legacy = lidar2img_from_legacy(r, t, k)
        v1 = lidar2img_from_v1(lidar2cam, k)
        np.testing.assert_allclose(legacy, v1, atol=1e-9)
        want = np.eye(4)
        want[:3, :4] = k @ np.c_[r.T, -r.T @ t]
        np.testing.assert_allclose(legacy, want, atol=1e-9)
        np.testing.assert_allclose(lidar2cam_from_sensor2lidar(r, t.reshape(3, 1)), lidar2cam, atol=1e-12)
        # the camera centre (t in the lidar frame) projects with depth 0; the optical axis with depth 1
        assert abs((legacy @ np.r_[t, 1])[2]) < 1e-9
        assert (legacy @ np.r_[t + r[:, 2], 1])[2] == pytest.approx(1.0)


def test_intrinsic_4x4_accepts_3x3_3x4_4x4() -> None:
    k = FRONT_K
    for arr in (k, np.c_[k, np.zeros(3)], intrinsic_4x4(k)):
        np.testing.assert_array_equal(intrinsic_4x4(arr), np.r_[np.c_[k, np.zeros(3)], [[0, 0, 0, 1]]])
    p = np.c_[k, [1.0, 2.0, 3.0]]  # a KITTI-style P with an offset column keeps it
    assert intrinsic_4x4(p)[:3, 3].tolist() == [1.0, 2.0, 3.0]


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: lidar2img_from_legacy(np.eye(3)[:, :2], np.zeros(3), FRONT_K), "sensor2lidar_rotation"),
        (lambda: lidar2img_from_legacy(np.eye(3), np.zeros(4), FRONT_K), "sensor2lidar_translation"),
        (lambda: lidar2img_from_legacy(np.eye(3), [0, float("nan"), 0], FRONT_K), "sensor2lidar_translation.*non-finite"),
        (lambda: lidar2img_from_legacy(np.zeros((3, 3)), np.zeros(3), FRONT_K), "sensor2lidar_rotation.*singular"),
        (lambda: lidar2img_from_legacy(np.eye(3), np.zeros(3), np.eye(2)), "cam intrinsic"),
        (lambda: lidar2img_from_legacy(np.eye(3), np.zeros(3), FRONT_K * np.inf), "cam intrinsic.*non-finite"),
        (lambda: lidar2img_from_v1(np.eye(4)[:3], FRONT_K), "lidar2cam"),
        (lambda: lidar2img_from_v1(np.full((4, 4), np.nan), FRONT_K), "lidar2cam.*non-finite"),
        (lambda: lidar2img_from_v1(np.eye(4), np.eye(3)[:2]), "cam intrinsic"),
    ],
)
def test_builders_reject_bad_input_naming_the_field(call, match) -> None:
    with pytest.raises(ValueError, match=match):
        call()


def test_projection_functions_reject_bad_shapes() -> None:
    with pytest.raises(ValueError, match="points must be"):
        project_points(torch.zeros(5, 3), torch.eye(4)[None, None], (8, 8))
    with pytest.raises(ValueError, match="grid2img must be"):
        project_points(torch.zeros(2, 5, 3), torch.eye(4)[None].expand(3, 1, 4, 4), (8, 8))
    with pytest.raises(ValueError, match="grid2img must be"):
        project_points(torch.zeros(1, 5, 3), torch.eye(3)[None, None], (8, 8))
    with pytest.raises(ValueError, match="pixel_rays"):
        pixel_rays(torch.zeros(1, 2, 3, 2), torch.eye(4)[None, None])
    with pytest.raises(ValueError, match="unproject_pixels"):
        unproject_pixels(torch.zeros(3, 3), torch.ones(3), torch.eye(4))
    with pytest.raises(ValueError, match="transform_points"):
        transform_points(torch.zeros(4, 2), torch.eye(4))


def test_transform_points_is_the_homogeneous_product_and_broadcasts() -> None:
    g = torch.Generator().manual_seed(3)
    pts = torch.randn(1, 7, 3, generator=g, dtype=torch.float64)
    mats = torch.randn(4, 1, 4, 4, generator=g, dtype=torch.float64)
    out = transform_points(pts, mats)  # (4, 7, 3)
    hom = torch.cat([pts, torch.ones(1, 7, 1, dtype=torch.float64)], -1)
    slow = torch.stack([torch.stack([mats[n, 0] @ hom[0, p] for p in range(7)]) for n in range(4)])[..., :3]
    assert out.shape == (4, 7, 3)
    torch.testing.assert_close(out, slow, rtol=1e-12, atol=1e-12)


def test_camera_views_check_shapes_project_and_select() -> None:
    k = torch.eye(4)
    k[0, 0] = k[1, 1] = 10.0
    k[0, 2], k[1, 2] = 8.0, 4.0
    g2c = torch.eye(4).expand(2, 3, 4, 4).clone()
    g2c[1, :, 2, 3] = 1.0  # sample 1: cameras 1 m behind
    c2i = k.expand(2, 3, 4, 4).clone()
    views = CameraViews(c2i @ g2c, g2c, c2i, (8, 16))
    assert (views.shape, views.image_hw) == ((2, 3), (8, 16))
    pts = torch.tensor([[[0.0, 0.0, 2.0]], [[0.0, 0.0, 2.0]]])
    uv, depth, vis = views.project(pts)
    assert depth[:, 0, 0].tolist() == [2.0, 3.0] and vis.all()
    torch.testing.assert_close(uv, project_points(pts, views.grid2img, (8, 16))[0])
    one = views.select([1])
    assert one.shape == (1, 3) and torch.equal(one.grid2cam[0], g2c[1])
    with pytest.raises(ValueError, match="CameraViews: grid2cam must be"):
        CameraViews(c2i @ g2c, g2c[:1], c2i, (8, 16))
    with pytest.raises(ValueError, match="CameraViews: grid2img must be"):
        CameraViews(torch.eye(4), g2c, c2i, (8, 16))


# ----------------------------------------------------------------------------- spherical mapping
def test_direction_angles_of_the_axes() -> None:
    dirs = torch.tensor([[0, 0, 1], [0, -1, 0], [0, 1, 0], [1, 0, 0], [-1, 0, 0], [1, 0, 1], [-1, 0, 1]], dtype=torch.float64)
    h, v = direction_angles(dirs * 3.7)  # length does not matter
    np.testing.assert_allclose(h[0].item(), 90.0)  # optical axis = (90, 90)
    np.testing.assert_allclose(v[0].item(), 90.0)
    np.testing.assert_allclose(v[[1, 2]].numpy(), [0.0, 180.0])  # up, down
    np.testing.assert_allclose(v[3:].numpy(), 90.0)  # horizontal directions
    np.testing.assert_allclose(h[[3, 4, 5, 6]].numpy(), [180.0, 0.0, 135.0, 45.0])  # right > 90 > left


def test_spherical_mapping_front_camera_fov_matches_analytic() -> None:
    m = SphericalMapping.from_intrinsics(FRONT_K, FRONT_HW, margin_deg=(8.0, 20.0))
    fx, cx, cy = FRONT_K[0, 0], FRONT_K[0, 2], FRONT_K[1, 2]
    h_fov = math.degrees(math.atan(cx / fx) + math.atan((1600 - cx) / fx))
    v_fov = math.degrees(math.atan(cy / fx) + math.atan((900 - cy) / fx))
    assert h_fov == pytest.approx(2 * math.degrees(math.atan(800 / 1266.4172)), abs=0.1)  # ~64.6 deg
    assert (m.h_range[1] - m.h_range[0]) - 2 * 20 == pytest.approx(h_fov, abs=0.5)
    assert (m.v_range[1] - m.v_range[0]) - 2 * 8 == pytest.approx(v_fov, abs=0.5)
    # the ranges themselves: the left image edge is at h = 90 - atan(cx / fx), the top at v = 90 - atan(cy / fy)
    assert m.h_range[0] + 20 == pytest.approx(90 - math.degrees(math.atan(cx / fx)), abs=0.5)
    assert m.v_range[0] + 8 == pytest.approx(90 - math.degrees(math.atan(cy / fx)), abs=0.5)
    # SceneRF's KITTI numbers (anchors §3.2), fx = 707.09, cx = 601.89, cy = 183.11, 370 x 1220 crop
    kitti = np.array([[707.0912, 0, 601.8873], [0, 707.0912, 183.1104], [0, 0, 1]])
    mk = SphericalMapping.from_intrinsics(kitti, (370, 1220))
    np.testing.assert_allclose(mk.h_range, (29.60, 151.11), atol=0.6)
    np.testing.assert_allclose(mk.v_range, (67.48, 112.73), atol=0.6)


def _cam_point(h_deg: float, v_deg: float, r: float = 10.0) -> torch.Tensor:
    """Camera-frame point with SceneRF angles (h, v), written from the definitions."""
    a, vv = math.radians(180 - h_deg), math.radians(v_deg)
    return torch.tensor([r * math.sin(vv) * math.cos(a), -r * math.cos(vv), r * math.sin(vv) * math.sin(a)], dtype=torch.float64)


def test_spherical_mapping_margins_behind_and_orientation() -> None:
    m = SphericalMapping.from_intrinsics(FRONT_K, FRONT_HW)
    fx, cx, cy = FRONT_K[0, 0], FRONT_K[0, 2], FRONT_K[1, 2]
    h_left = 90 - math.degrees(math.atan(cx / fx))
    v_top = 90 - math.degrees(math.atan(cy / fx))
    pts = torch.stack([
        _cam_point(90, 90),  # optical axis: inside
        _cam_point(h_left - 15, 90),  # 15 deg left of the image, margin 20: inside
        _cam_point(h_left - 25, 90),  # 25 deg left: outside
        _cam_point(90, v_top - 5),  # 5 deg above the image, margin 8: inside
        _cam_point(90, v_top - 12),  # outside
        torch.tensor([0.0, 0.0, -5.0], dtype=torch.float64),  # behind the camera
        torch.tensor([0.5, 0.2, -5.0], dtype=torch.float64),
        torch.tensor([-0.5, 0.2, -5.0], dtype=torch.float64),
    ])
    uv, inside = m.to_unit(pts)
    assert inside.tolist() == [True, True, False, True, False, False, False, False]
    # a point just outside the image (pixel u = -50) is not visible in the image but is on the sphere
    k4 = torch.from_numpy(intrinsic_4x4(FRONT_K))[None, None]
    p = unproject_pixels(torch.tensor([[-50.0, cy]], dtype=torch.float64), torch.tensor([10.0], dtype=torch.float64),
                         k4[0, 0])
    _, _, vis = project_points(p[None], k4, FRONT_HW)
    assert not vis.any() and m.to_unit(p)[1].all()
    # orientation: sphere u grows from the image's left edge to its right edge, v from top to bottom
    corners = unproject_pixels(torch.tensor([[0.0, cy], [1600.0, cy], [cx, 0.0], [cx, 900.0]], dtype=torch.float64),
                               torch.full((4,), 5.0, dtype=torch.float64), k4[0, 0])
    cuv, cin = m.to_unit(corners)
    assert cin.all()
    assert cuv[0, 0] < 0.5 < cuv[1, 0] and cuv[2, 1] < 0.5 < cuv[3, 1]
    # the image occupies the middle of the sphere map: its left edge sits at margin / total width
    assert cuv[0, 0].item() == pytest.approx(20 / (m.h_range[1] - m.h_range[0]), abs=0.01)


def test_sphere_grid_directions_round_trip_through_to_unit() -> None:
    m = SphericalMapping.from_intrinsics(FRONT_K, FRONT_HW)
    hs, ws = 9, 16
    d = m.grid_directions((hs, ws), dtype=torch.float64)
    assert d.shape == (hs, ws, 3)
    np.testing.assert_allclose(d.norm(dim=-1).numpy(), 1.0, atol=1e-12)
    uv, inside = m.to_unit(d)
    assert inside.all()
    want_u = (np.arange(ws) + 0.5) / ws
    want_v = (np.arange(hs) + 0.5) / hs
    np.testing.assert_allclose(uv[..., 0].numpy(), np.broadcast_to(want_u, (hs, ws)), atol=1e-9)
    np.testing.assert_allclose(uv[..., 1].numpy(), np.broadcast_to(want_v[:, None], (hs, ws)), atol=1e-9)
    # cell (2, 3) points along the direction with that cell's (h, v), written from the angle definitions
    h = m.h_range[0] + want_u[3] * (m.h_range[1] - m.h_range[0])
    v = m.v_range[0] + want_v[2] * (m.v_range[1] - m.v_range[0])
    np.testing.assert_allclose(d[2, 3].numpy(), (_cam_point(h, v, 1.0)).numpy(), atol=1e-12)
