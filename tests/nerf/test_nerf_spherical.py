"""SphericalFeatures: image features resampled onto the extended-FOV angular grid, and point lookup."""

from __future__ import annotations

import math

import pytest
import torch

from hybridocc.geometry import SphericalMapping
from hybridocc.model.nerf import SphericalFeatures
from tests.helpers.sync_counter import count_host_syncs, kinds

IMAGE_HW = (64, 96)
FEAT_HW = (16, 24)


def intrinsics(fx: float, cx: float, cy: float) -> torch.Tensor:
    k = torch.eye(4)
    k[0, 0] = k[1, 1] = fx
    k[0, 2], k[1, 2] = cx, cy
    return k


def ramp_features(b: int, n: int) -> torch.Tensor:
    """(B, N, 3, h, w): channel 0 = u / W and channel 1 = v / H of each feature cell's centre in the
    input image (linear ramps), channel 2 = camera-dependent constant."""
    (h, w), (hh, ww) = FEAT_HW, IMAGE_HW
    u = ((torch.arange(w) + 0.5) * ww / w / ww).expand(h, w)
    v = ((torch.arange(h) + 0.5) * hh / h / hh).unsqueeze(1).expand(h, w)
    f = torch.stack([u, v, torch.ones(h, w)]).expand(b, n, 3, h, w).clone()
    f[:, :, 2] *= torch.arange(1, b * n + 1, dtype=torch.float32).reshape(b, n, 1, 1)
    return f


def rig() -> torch.Tensor:
    cams = torch.stack([intrinsics(80.0, 48.0, 32.0), intrinsics(60.0, 40.0, 30.0)])
    return torch.stack([cams, cams.flip(0)])  # (B=2, N=2, 4, 4): per-batch intrinsics differ


def pixel_point(k: torch.Tensor, u: float, v: float, z: float) -> torch.Tensor:
    return torch.tensor([(u - float(k[0, 2])) / float(k[0, 0]) * z, (v - float(k[1, 2])) / float(k[1, 1]) * z, z])


def test_per_camera_mapping_matches_geometry():
    cam = rig()
    sph = SphericalFeatures.build(ramp_features(2, 2), cam, IMAGE_HW, (8.0, 20.0))
    for b in range(2):
        for n in range(2):
            m = SphericalMapping.from_intrinsics(cam[b, n, :3, :3].double().numpy(), IMAGE_HW, (8.0, 20.0))
            assert sph.h_range[b, n].tolist() == pytest.approx(m.h_range, abs=1e-4)
            assert sph.v_range[b, n].tolist() == pytest.approx(m.v_range, abs=1e-4)
            pts = torch.randn(50, 3) + torch.tensor([0.0, 0.0, 2.0])
            uv, inside = sph.to_unit(pts.expand(2, 2, 50, 3).contiguous())
            uv_ref, in_ref = m.to_unit(pts)
            assert torch.equal(inside[b, n], in_ref)
            torch.testing.assert_close(uv[b, n][in_ref], uv_ref[in_ref].float(), atol=1e-5, rtol=0)
    # sphere size ~ feature size times the extended/image FOV ratios
    hs, ws = sph.sphere_hw
    assert 16 * 1.2 < hs < 16 * 1.6 and 24 * 1.3 < ws < 24 * 1.9
    assert sph.maps.shape == (2, 2, 4, hs, ws)


def test_cell_centre_points_return_the_pixel_feature():
    cam = rig()
    sph = SphericalFeatures.build(ramp_features(2, 2), cam, IMAGE_HW)
    hs, ws = sph.sphere_hw
    b, n = 1, 0
    m = SphericalMapping.from_intrinsics(cam[b, n, :3, :3].double().numpy(), IMAGE_HW, (8.0, 20.0))
    dirs = m.grid_directions((hs, ws), dtype=torch.float64)
    k = cam[b, n, :3, :3].double()
    pix = dirs @ k.T
    u, v = pix[..., 0] / pix[..., 2], pix[..., 1] / pix[..., 2]
    # interior of the image, away from the half feature cell at the border where zero padding enters
    interior = (u > 4) & (u < 92) & (v > 4) & (v < 60)
    pts = (dirs[interior] * 7.0).float()  # any depth along the direction
    p = torch.zeros(2, 2, pts.shape[0], 3)
    p[b, n] = pts
    feat, inside = sph.lookup(p)
    assert inside[b, n].all()
    torch.testing.assert_close(feat[b, n, :, 0], (u[interior] / 96).float(), atol=1e-4, rtol=0)
    torch.testing.assert_close(feat[b, n, :, 1], (v[interior] / 64).float(), atol=1e-4, rtol=0)
    torch.testing.assert_close(feat[b, n, :, 2], torch.full((pts.shape[0],), 3.0), atol=1e-4, rtol=0)
    torch.testing.assert_close(feat[b, n, :, 3], torch.ones(pts.shape[0]))


def test_generic_point_returns_its_pixel_feature_on_a_fine_sphere():
    cam = rig()
    # A sphere 4x finer than the default: the angular interpolation error (tan curvature) shrinks 16x.
    sph = SphericalFeatures.build(ramp_features(2, 2), cam, IMAGE_HW, sphere_hw=(96, 176))
    k = cam[0, 1]
    pts = torch.stack([pixel_point(k, 30.3, 20.7, 5.0), pixel_point(k, 52.1, 41.9, 12.0)])
    p = torch.zeros(2, 2, 2, 3)
    p[0, 1] = pts
    feat, inside = sph.lookup(p)
    assert inside[0, 1].all()
    torch.testing.assert_close(feat[0, 1, :, 0], torch.tensor([30.3, 52.1]) / 96, atol=2e-4, rtol=0)
    torch.testing.assert_close(feat[0, 1, :, 1], torch.tensor([20.7, 41.9]) / 64, atol=2e-4, rtol=0)


def test_behind_and_margin_points():
    cam = rig()
    sph = SphericalFeatures.build(ramp_features(2, 2), cam, IMAGE_HW)
    k = cam[0, 0]
    fx, cx = float(k[0, 0]), float(k[0, 2])
    right_edge = math.atan((96 - cx) / fx)  # horizontal angle of the right image border
    ang = right_edge + math.radians(10.0)  # 10 deg beyond the border: inside the 20 deg margin
    beyond = torch.tensor([math.sin(ang), 0.0, math.cos(ang)]) * 10
    behind = torch.tensor([0.1, 0.2, -5.0])
    far_out = torch.tensor([math.sin(right_edge + math.radians(30)), 0.0, math.cos(right_edge + math.radians(30))])
    centre = pixel_point(k, 48.0, 32.0, 4.0)
    p = torch.zeros(2, 2, 4, 3)
    p[0, 0] = torch.stack([beyond, behind, far_out, centre])
    feat, inside = sph.lookup(p)
    assert inside[0, 0].tolist() == [True, False, False, True]
    assert float(feat[0, 0, 0, 3]) == 0.0  # validity channel: outside the image
    assert torch.equal(feat[0, 0, 0], torch.zeros(4))  # "no feature"
    assert torch.equal(feat[0, 0, 1], torch.zeros(4)) and torch.equal(feat[0, 0, 2], torch.zeros(4))
    assert float(feat[0, 0, 3, 3]) == pytest.approx(1.0)


def test_flat_lookup_matches_grid_sample_and_gradients():
    torch.manual_seed(0)
    cam = rig()
    feats = torch.randn(2, 2, 5, *FEAT_HW, requires_grad=True)
    sph = SphericalFeatures.build(feats, cam, IMAGE_HW)
    pts = torch.randn(2, 2, 300, 3) * torch.tensor([4.0, 3.0, 2.0]) + torch.tensor([0.0, 0.0, 3.0])
    dense, inside = sph.lookup(pts)
    cam_index = torch.arange(4).reshape(2, 2, 1).expand(2, 2, 300).reshape(-1)
    flat, inside_flat = sph.lookup_flat(cam_index, pts.reshape(-1, 3))
    assert inside.any() and (~inside).any()
    assert torch.equal(inside.reshape(-1), inside_flat)
    torch.testing.assert_close(flat, dense.reshape(-1, 6), atol=1e-5, rtol=1e-5)
    flat.sum().backward()
    assert feats.grad is not None and feats.grad.abs().sum() > 0


def test_bad_inputs():
    with pytest.raises(ValueError, match="feats"):
        SphericalFeatures.build(torch.zeros(2, 3, 16, 24), rig(), IMAGE_HW)
    bad = rig().clone()
    bad[0, 0, 0, 3] = 5.0
    with pytest.raises(ValueError, match="pinhole"):
        SphericalFeatures.build(ramp_features(2, 2), bad, IMAGE_HW)
    sph = SphericalFeatures.build(ramp_features(2, 2), rig(), IMAGE_HW)
    with pytest.raises(ValueError, match="points"):
        sph.lookup(torch.zeros(2, 3, 4, 3))


def test_device_ranges_and_directions_match_the_per_camera_mapping():
    """sphere_ranges / sphere_directions (all cameras at once, tensor ops) against SphericalMapping (one camera,
    numpy), the reference: same ranges and cell directions to float64 rounding, nuScenes-sized input too."""
    from hybridocc.model.nerf.spherical import sphere_directions, sphere_ranges

    g = torch.Generator().manual_seed(0)
    for image_hw in (IMAGE_HW, (928, 1600)):
        h, w = image_hw
        k = torch.eye(3, dtype=torch.float64).repeat(5, 1, 1)
        k[:, 0, 0] = (0.5 + torch.rand(5, generator=g, dtype=torch.float64)) * w
        k[:, 1, 1] = k[:, 0, 0] * (1 + 0.02 * torch.rand(5, generator=g, dtype=torch.float64))
        k[:, 0, 2] = w / 2 + 10 * torch.randn(5, generator=g, dtype=torch.float64)
        k[:, 1, 2] = h / 2 + 10 * torch.randn(5, generator=g, dtype=torch.float64)
        h_range, v_range = sphere_ranges(k, image_hw, (8.0, 20.0))
        dirs = sphere_directions(h_range, v_range, (7, 11))
        for i in range(5):
            m = SphericalMapping.from_intrinsics(k[i].numpy(), image_hw, (8.0, 20.0))
            assert h_range[i].tolist() == pytest.approx(m.h_range, abs=1e-9)
            assert v_range[i].tolist() == pytest.approx(m.v_range, abs=1e-9)
            torch.testing.assert_close(dirs[i], m.grid_directions((7, 11), dtype=torch.float64), atol=1e-12, rtol=0)


def test_build_reads_the_host_once():
    """The map size is a shape (host), read together with the pinhole check: one read per build, no numpy."""
    sph = SphericalFeatures.build(ramp_features(2, 2), rig(), IMAGE_HW)  # warm the border-pixel constant
    with count_host_syncs(prefix="", methods=("tolist", "item", "numpy", "cpu", "__float__")) as reads:
        again = SphericalFeatures.build(ramp_features(2, 2), rig(), IMAGE_HW)
    assert kinds(reads) == {"tolist": 1}
    assert torch.equal(again.maps, sph.maps)


def test_reduced_precision_features_give_maps_in_their_dtype_without_autograd():
    """bf16 features (autocast inference): the no-grad maps are bf16 and equal the float32 maps of the same
    features to bf16 rounding (positions of the taps stay float32); with autograd they stay float32. The flat
    lookup reads bf16 maps in float32 and agrees with the float32 maps' lookup."""
    torch.manual_seed(1)
    cam = rig()
    feats = torch.randn(2, 2, 5, *FEAT_HW).bfloat16()
    with torch.no_grad():
        low = SphericalFeatures.build(feats, cam, IMAGE_HW)
        full = SphericalFeatures.build(feats.float(), cam, IMAGE_HW)
    assert low.maps.dtype == torch.bfloat16 and full.maps.dtype == torch.float32
    assert low.maps.permute(0, 1, 3, 4, 2).is_contiguous()  # channels-last, as the float32 maps
    assert full.maps.abs().amax() > 1.0
    torch.testing.assert_close(low.maps.float(), full.maps, atol=0.02, rtol=0.02)
    assert torch.equal(low.maps[:, :, -1].float(), full.maps[:, :, -1])  # validity is exact
    assert not torch.equal(low.maps.float(), full.maps)  # really rounded (the test would pass on float32 maps)
    pts = torch.randn(4 * 200, 3) * torch.tensor([4.0, 3.0, 2.0]) + torch.tensor([0.0, 0.0, 3.0])
    cam_index = torch.arange(4).repeat_interleave(200)
    got, inside = low.lookup_flat(cam_index, pts)
    want, inside_full = full.lookup_flat(cam_index, pts)
    assert got.dtype == torch.float32 and torch.equal(inside, inside_full) and inside.any()
    torch.testing.assert_close(got, want, atol=0.03, rtol=0.03)
    dense, _ = low.lookup(pts.reshape(2, 2, 200, 3))
    assert dense.dtype == torch.float32
    torch.testing.assert_close(dense.reshape(-1, 6), got, atol=1e-5, rtol=1e-5)
    grad_feats = feats.float().requires_grad_()
    assert SphericalFeatures.build(grad_feats.bfloat16(), cam, IMAGE_HW).maps.dtype == torch.float32
