"""SphereGeometry (the camera-only part of a sphere-map build) and its reuse across the NeRF levels of one
forward: same maps bit for bit, one host read per forward instead of one per level,
and a cache that never serves the geometry of other or modified cameras."""

from __future__ import annotations

import copy
import os
import pickle

import pytest
import torch

from hybridocc.model.nerf import NerfBranch, SphereGeometry, SphericalFeatures
from hybridocc.model.nerf.branch import SphereGeometryCache

from tests.helpers.nerf import GRID, toy_batch, views_of
from tests.helpers.sync_counter import PACKAGE_DIR, count_host_syncs

LEVEL_FEAT_HW = ((16, 24), (8, 12), (16, 24))
"""Feature-map sizes of three levels: two share a size (one cached sampling grid), one differs."""


pytestmark = pytest.mark.usefixtures("single_thread")  # tests/nerf/conftest.py


def level_feats(seed: int = 0, b: int = 2, n: int = 2, c: int = 8) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(b, n, c, h, w, generator=g) for h, w in LEVEL_FEAT_HW]


def three_level_branch(**kw) -> NerfBranch:
    args = dict(levels=3, field="tiny", width=16, num_blocks=2, points_per_ray=16, num_candidates=48,
                rays_per_camera=40, near=0.5, far=12.0, bce_voxels=64)
    args.update(kw)
    torch.manual_seed(0)
    return NerfBranch(8, **args)


class NoCache(SphereGeometryCache):
    """The slow, obvious form: a fresh geometry for every build (what the branch did before the cache)."""

    def get(self, cam2img, image_hw, margin_deg, device):
        return SphereGeometry.from_cameras(cam2img, image_hw, margin_deg, device)


def count_reads(fn, folder: str = os.path.join("model", "nerf") + os.sep):
    """Run fn(); -> (its result, number of host reads (tolist/item/bool/int/float/index/cpu/numpy) made
    directly from files under ``folder``)."""
    with count_host_syncs(prefix=PACKAGE_DIR + folder) as reads:
        out = fn()
    return out, sum(reads.values())


# ------------------------------------------------------------------------------ SphereGeometry
def test_build_on_a_shared_geometry_is_bit_identical():
    batch = toy_batch()
    cam2img, hw = batch["views"].cam2img, batch["views"].image_hw
    geometry = SphereGeometry.from_cameras(cam2img, hw, (8.0, 20.0))
    for feats in level_feats() + [level_feats()[0].double()]:
        alone = SphericalFeatures.build(feats, cam2img, hw, (8.0, 20.0))
        shared = SphericalFeatures.build(feats, cam2img, hw, (8.0, 20.0), geometry=geometry)
        assert shared.maps.dtype == alone.maps.dtype == feats.dtype
        assert torch.equal(shared.maps, alone.maps)
        assert torch.equal(shared.h_range, alone.h_range) and torch.equal(shared.v_range, alone.v_range)
    # explicit map size too
    feats = level_feats()[1]
    assert torch.equal(SphericalFeatures.build(feats, cam2img, hw, sphere_hw=(9, 31), geometry=geometry).maps,
                       SphericalFeatures.build(feats, cam2img, hw, sphere_hw=(9, 31)).maps)
    # one sampling grid per (size, dtype): the two equal-size levels share it
    assert len(geometry._grids) == 4  # float32 at the two level sizes, float64 at the first, (9, 31) float32
    g1 = geometry.sampling_grid(geometry.map_size(LEVEL_FEAT_HW[0]), torch.float32)
    assert g1[0] is geometry.sampling_grid(geometry.map_size(LEVEL_FEAT_HW[2]), torch.float32)[0]


def test_geometry_reads_the_host_once_and_builds_on_it_read_nothing():
    batch = toy_batch()
    cam2img, hw = batch["views"].cam2img, batch["views"].image_hw
    SphericalFeatures.build(level_feats()[0], cam2img, hw)  # warm the border-pixel constant
    geometry, reads = count_reads(lambda: SphereGeometry.from_cameras(cam2img, hw, (8.0, 20.0)))
    assert reads == 1
    _, reads = count_reads(lambda: [SphericalFeatures.build(f, cam2img, hw, geometry=geometry) for f in level_feats()])
    assert reads == 0


def test_geometry_mismatch_and_bad_inputs_are_errors():
    batch = toy_batch()
    cam2img, hw = batch["views"].cam2img, batch["views"].image_hw
    geometry = SphereGeometry.from_cameras(cam2img, hw, (8.0, 20.0))
    feats = level_feats()[0]
    with pytest.raises(ValueError, match=r"sphere geometry is for cameras \(2, 2\)"):
        SphericalFeatures.build(feats[:1], cam2img[:1], hw, geometry=geometry)
    with pytest.raises(ValueError, match="image"):
        SphericalFeatures.build(feats, cam2img, (32, 48), geometry=geometry)
    with pytest.raises(ValueError, match="margin"):
        SphericalFeatures.build(feats, cam2img, hw, (5.0, 5.0), geometry=geometry)
    with pytest.raises(ValueError, match=r"cam2img must be \(B, N, 4, 4\)"):
        SphereGeometry.from_cameras(cam2img[0], hw)
    with pytest.raises(ValueError, match="holds no camera"):
        SphereGeometry.from_cameras(cam2img[:0], hw)
    with pytest.raises(ValueError, match="bad image_hw"):
        SphereGeometry.from_cameras(cam2img, (0, 96))
    with pytest.raises(ValueError, match="sphere_hw"):
        geometry.sampling_grid((0, 4), torch.float32)
    bad = cam2img.clone()
    bad[..., 0, 3] = 1.0
    with pytest.raises(ValueError, match="pinhole"):
        SphereGeometry.from_cameras(bad, hw)
    # a K in the wrong units: the map-size check (only where the size is derived from it)
    narrow = cam2img.clone()
    narrow[..., 0, 0] = narrow[..., 1, 1] = 5000.0  # a 0.7-degree view for 96 pixels
    far = SphereGeometry.from_cameras(narrow, hw)
    with pytest.raises(ValueError, match="sees only"):
        far.map_size((16, 24))
    assert SphericalFeatures.build(feats, narrow, hw, sphere_hw=(8, 8), geometry=far).maps.shape[-2:] == (8, 8)


# ------------------------------------------------------------------------------ the branch's cache
def _forward_levels(branch: NerfBranch, feats: list[torch.Tensor], views):
    """The model's call order: branch(level, ...) for each of its levels, coarse to fine."""
    return [branch(level, f, views, GRID, None, None).occupancy for level, f in zip(branch.level_ids, feats)]


def test_levels_of_one_forward_share_the_geometry_with_the_same_result():
    batch = toy_batch(1)
    views, feats = batch["views"], level_feats(1)
    cached, plain = three_level_branch().eval(), three_level_branch().eval()
    plain.geometry_cache = NoCache()
    for level_idx, f in enumerate(feats):
        assert torch.equal(cached.build_sphere(f, views, level_idx).maps,
                           SphericalFeatures.build(f, views.cam2img, views.image_hw, cached.margin_deg).maps)
    with torch.no_grad():
        a, reads_cached = count_reads(lambda: _forward_levels(cached, feats, views))
        b, reads_plain = count_reads(lambda: _forward_levels(plain, feats, views))
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    assert (reads_cached, reads_plain) == (1, 3)  # the map size: once per forward, not once per level


def test_training_forward_with_targets_is_unchanged_by_the_cache():
    from hybridocc.model.outputs import LevelTargets

    batch = toy_batch(2)
    views, feats = batch["views"], level_feats(2)
    targets = LevelTargets(labels=batch["bce_labels"], depth=batch["depth"])
    outs = []
    for cache in (SphereGeometryCache(), NoCache()):
        branch = three_level_branch().train()
        branch.geometry_cache = cache
        torch.manual_seed(5)
        res = [branch(level, f, views, GRID, None, targets) for level, f in zip(branch.level_ids, feats)]
        outs.append(res)
    for x, y in zip(*outs):
        assert torch.equal(x.occupancy, y.occupancy)
        assert torch.equal(x.loss.value, y.loss.value)
        assert torch.equal(x.diagnostics.depth_pred, y.diagnostics.depth_pred)


def test_the_cache_serves_only_the_same_unmodified_cameras():
    batch = toy_batch()
    views = batch["views"]
    branch = three_level_branch().eval()
    cache = branch.geometry_cache
    g = cache.get(views.cam2img, views.image_hw, branch.margin_deg, "cpu")
    assert cache.get(views.cam2img, views.image_hw, branch.margin_deg, "cpu") is g
    # equal values in another tensor: made again (identity, not a value read, decides)
    other = cache.get(views.cam2img.clone(), views.image_hw, branch.margin_deg, "cpu")
    assert other is not g
    assert torch.equal(other.h_range, g.h_range)
    # another image size or margin
    cam = views.cam2img.clone()
    g = cache.get(cam, views.image_hw, branch.margin_deg, "cpu")
    assert cache.get(cam, (32, 48), branch.margin_deg, "cpu") is not g
    g = cache.get(cam, views.image_hw, branch.margin_deg, "cpu")
    assert cache.get(cam, views.image_hw, (1.0, 2.0), "cpu") is not g
    # modified in place (augmentation writing into the batch): made again, the maps follow the new K
    g = cache.get(cam, views.image_hw, branch.margin_deg, "cpu")
    cam[..., 0, 0] *= 1.5
    fresh = cache.get(cam, views.image_hw, branch.margin_deg, "cpu")
    assert fresh is not g
    new_views = views_of(cam, views.grid2cam)
    f = level_feats()[0]
    assert torch.equal(branch.build_sphere(f, new_views).maps,
                       SphericalFeatures.build(f, cam, views.image_hw, branch.margin_deg).maps)
    # the cache holds no reference that keeps the cameras alive
    import gc
    import weakref

    gone = torch.eye(4).expand(2, 2, 4, 4).clone()
    ref = weakref.ref(gone)
    cache.get(gone, views.image_hw, branch.margin_deg, "cpu")
    del gone
    gc.collect()
    assert ref() is None


def test_first_level_of_a_forward_refreshes_the_geometry():
    batch = toy_batch()
    views, feats = batch["views"], level_feats()
    branch = three_level_branch().eval()
    with torch.no_grad():
        branch(branch.level_ids[1], feats[1], views, GRID, None, None)
        g = branch.geometry_cache._geometry
        branch(branch.level_ids[2], feats[2], views, GRID, None, None)
        assert branch.geometry_cache._geometry is g  # later level, same cameras: reused
        branch(branch.level_ids[0], feats[0], views, GRID, None, None)
        assert branch.geometry_cache._geometry is not g  # a new forward starts: made again


def test_branch_copies_and_pickles_with_an_empty_cache():
    batch = toy_batch()
    branch = three_level_branch().eval()
    branch.build_sphere(level_feats()[0], batch["views"])
    assert branch.geometry_cache._geometry is not None
    twin = copy.deepcopy(branch)
    assert twin.geometry_cache._geometry is None
    again = pickle.loads(pickle.dumps(branch))
    assert again.geometry_cache._geometry is None
    f = level_feats()[0]
    assert torch.equal(again.build_sphere(f, batch["views"]).maps, branch.build_sphere(f, batch["views"]).maps)


def test_sampling_taps_read_what_grid_sample_reads():
    """The cached 4-tap (index, weight x validity) form of the sampling grid, gathered as rows of a
    channels-last map, equals F.grid_sample(bilinear, zeros, align_corners=False) times validity, float64,
    for a map size that is not the image's (cells off the map, behind the camera and invalid included)."""
    batch = toy_batch()
    cam2img, hw = batch["views"].cam2img, batch["views"].image_hw
    geometry = SphereGeometry.from_cameras(cam2img, hw, (8.0, 20.0))
    sphere_hw, (h, w), c = (11, 37), (7, 13), 5
    grid, valid = geometry.sampling_grid(sphere_hw, torch.float64)
    index, weight = geometry.sampling_taps(sphere_hw, (h, w), torch.float64)
    bn = grid.shape[0]
    assert index.shape == weight.shape == (bn, sphere_hw[0] * sphere_hw[1], 4) and weight.dtype == torch.float64
    assert geometry.sampling_taps(sphere_hw, (h, w), torch.float64)[0] is index  # cached
    assert (~valid).any() and valid.any() and int(index.max()) < h * w and int(index.min()) >= 0
    maps = torch.randn(bn, c, h, w, dtype=torch.float64)
    want = torch.nn.functional.grid_sample(maps, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    want = (want * valid[:, None]).permute(0, 2, 3, 1).reshape(bn, -1, c)
    rows = maps.permute(0, 2, 3, 1).reshape(bn, h * w, c)
    got = (rows[torch.arange(bn)[:, None, None], index] * weight[..., None]).sum(2)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


def test_build_with_autograd_equals_grid_sample_values_and_feature_gradients():
    """The training build (one embedding_bag over every camera's rows) against the plain form it replaced:
    F.grid_sample(bilinear, zeros, align_corners=False) of each camera's map times validity, plus the validity
    channel; values and the features' gradient under a random upstream gradient, float64, channels-last and
    contiguous feature layouts, a map size that is not the image's (cells off the map and invalid included)."""
    batch = toy_batch()
    cam2img, hw = batch["views"].cam2img, batch["views"].image_hw
    b, n = cam2img.shape[:2]
    geometry = SphereGeometry.from_cameras(cam2img, hw, (8.0, 20.0))
    sphere_hw, (h, w), c = (11, 37), (7, 13), 5
    grid, valid = geometry.sampling_grid(sphere_hw, torch.float64)
    assert (~valid).any() and valid.any()
    g = torch.Generator().manual_seed(3)
    base = torch.randn(b, n, c, h, w, dtype=torch.float64, generator=g)
    upstream = torch.randn(b, n, c + 1, *sphere_hw, dtype=torch.float64, generator=g)
    for layout in (torch.contiguous_format, torch.channels_last):
        feats = base.reshape(b * n, c, h, w).contiguous(memory_format=layout).reshape(b, n, c, h, w)
        feats.requires_grad_()
        got = SphericalFeatures.build(feats, cam2img, hw, (8.0, 20.0), sphere_hw, geometry).maps
        assert got.requires_grad and got.shape == (b, n, c + 1, *sphere_hw)
        (got_grad,) = torch.autograd.grad((got * upstream).sum(), feats)

        ref_feats = base.clone().requires_grad_()
        sampled = torch.nn.functional.grid_sample(ref_feats.reshape(b * n, c, h, w), grid, mode="bilinear",
                                                  padding_mode="zeros", align_corners=False)
        v = valid.to(torch.float64)[:, None]  # (B·N, 1, Hs, Ws)
        want = torch.cat([sampled * v, v], dim=1).reshape(b, n, c + 1, *sphere_hw)
        (want_grad,) = torch.autograd.grad((want * upstream).sum(), ref_feats)
        torch.testing.assert_close(got.detach(), want, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(got_grad, want_grad, rtol=1e-12, atol=1e-12)
        assert got_grad.abs().sum() > 0
