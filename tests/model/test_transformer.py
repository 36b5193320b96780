"""Transformer branch: SCA semantics, re-batching, sparse selection, shapes, gradients."""

from __future__ import annotations

import pytest
import torch

from hybridocc.geometry import NUSCENES_GRID, SEMANTICKITTI_GRID, VoxelGrid
from hybridocc.model.build import build_criterion, build_model
from hybridocc.model.transformer import (
    QuerySet, RebatchPlan, SpatialCrossAttention, cap_mask, rebatch_visible, select_children,
)
from hybridocc.model.transformer.attention import project_queries
from tests.helpers.tiny import assert_packed_equals_padded, tiny_batch, tiny_config


def _identity_sca(dim: int) -> SpatialCrossAttention:
    sca = SpatialCrossAttention(dim, num_heads=1, num_levels=1, num_points=2, dropout=0.0)
    with torch.no_grad():
        sca.deform.sampling_offsets.weight.zero_()
        sca.deform.sampling_offsets.bias.zero_()  # every point samples at the reference point
        sca.deform.value_proj.weight.copy_(torch.eye(dim))
        sca.deform.value_proj.bias.zero_()
        sca.output_proj.weight.copy_(torch.eye(dim))
        sca.output_proj.bias.zero_()
    return sca


def test_sca_averages_over_the_cameras_that_see_the_voxel():
    dim, h, w = 4, 5, 7
    a, b = torch.tensor([1.0, 2.0, 3.0, 4.0]), torch.tensor([-1.0, 0.0, 5.0, 2.0])
    # value (B=1, N=2, S, C): camera 0 is constant a, camera 1 constant b.
    value = torch.stack([a.expand(h * w, dim), b.expand(h * w, dim)]).unsqueeze(0)
    shapes = torch.tensor([[h, w]])
    query = torch.zeros(3, dim)
    batch = torch.zeros(3, dtype=torch.long)
    ref = torch.full((3, 2, 2), 0.5)  # centre of both images
    visible = torch.tensor([[True, False], [True, True], [False, False]])
    out = _identity_sca(dim)(query, batch, ref, visible, value, shapes, batch_size=1)
    torch.testing.assert_close(out[0], a)  # seen by camera 0 only: exactly its features
    torch.testing.assert_close(out[1], (a + b) / 2)  # seen by both: their mean, not the sum, not /N
    torch.testing.assert_close(out[2], torch.zeros(dim))  # seen by none: nothing added


def test_sca_uses_each_batch_elements_own_visibility():
    """SurroundOcc computes visibility from batch element 0 for all; here each element uses its own."""
    dim, h, w = 2, 4, 4
    value = torch.stack([torch.ones(h * w, dim), 3 * torch.ones(h * w, dim)]).unsqueeze(1)  # (B=2, N=1, S, C)
    query = torch.zeros(2, dim)
    qbatch = torch.tensor([0, 1])
    ref = torch.full((2, 1, 2), 0.5)
    visible = torch.tensor([[False], [True]])  # element 0 sees nothing, element 1 sees its camera
    out = _identity_sca(dim)(query, qbatch, ref, visible, value, torch.tensor([[h, w]]), batch_size=2)
    torch.testing.assert_close(out[0], torch.zeros(dim))
    torch.testing.assert_close(out[1], 3 * torch.ones(dim))


def test_project_queries_uses_per_sample_cameras():
    batch = tiny_batch(batch_size=2)
    batch.views.grid2img[1] = batch.views.grid2img[1][[1, 0]]  # sample 1 has its cameras swapped
    centers = torch.tensor([[0.0, 8.0, 0.0], [0.0, 8.0, 0.0]])  # 8 m in front of the car
    _, visible = project_queries(centers, torch.tensor([0, 1]), batch.views)
    assert visible[0].tolist() == [True, False]
    assert visible[1].tolist() == [False, True]


def test_rebatch_groups_pairs_without_loops():
    qbatch = torch.tensor([0, 0, 1, 1, 1])
    visible = torch.tensor([[1, 0], [1, 1], [0, 1], [1, 1], [0, 0]], dtype=torch.bool)
    q, cam, group, slot, padded, mask = rebatch_visible(qbatch, visible, 2, 2)
    groups = {g: sorted(padded[g][mask[g]].tolist()) for g in range(4)}
    assert groups == {0: [0, 1], 1: [1], 2: [3], 3: [2, 3]}
    assert padded.shape == (4, 2) and int(mask.sum()) == 6
    assert torch.equal(padded[group, slot], q)


def test_sparse_selection_matches_hand_made_mask():
    coarse = VoxelGrid((0, 0, 0), (4, 4, 2), (2, 2, 1))
    fine = coarse.finer()
    occupied = torch.zeros(1, 2, 2, 1, dtype=torch.bool)
    occupied[0, 1, 0, 0] = True
    children = select_children(occupied, fine)
    expected = torch.zeros(1, 4, 4, 2, dtype=torch.bool)
    expected[0, 2:4, 0:2, 0:2] = True
    assert torch.equal(children, expected)
    qs = QuerySet.from_mask(children, fine)
    assert qs.size == 8 and set(map(tuple, qs.index.tolist())) == {(x, y, z) for x in (2, 3) for y in (0, 1) for z in (0, 1)}
    # parents of those children are the one selected coarse voxel
    coarse_qs = QuerySet.from_mask(occupied, coarse)
    assert qs.parents_in(coarse_qs).tolist() == [0] * 8


def test_cap_mask_keeps_most_confident():
    mask = torch.ones(2, 2, 2, 2, dtype=torch.bool)
    score = torch.arange(16, dtype=torch.float32).view(2, 2, 2, 2)
    capped = cap_mask(mask, score, 3)
    assert capped.reshape(2, -1).sum(1).tolist() == [3, 3]
    assert capped.reshape(2, -1)[0, -3:].all() and capped.reshape(2, -1)[1, -3:].all()
    assert torch.equal(cap_mask(mask, score, 0), mask)


@pytest.mark.parametrize("grid,shapes", [
    (NUSCENES_GRID, [(25, 25, 2), (50, 50, 4), (100, 100, 8), (200, 200, 16)]),
    (SEMANTICKITTI_GRID, [(32, 32, 4), (64, 64, 8), (128, 128, 16), (256, 256, 32)]),
])
def test_level_grids(grid, shapes):
    assert [g.shape for g in grid.pyramid(4)] == shapes
    sizes = [g.voxel_size for g in grid.pyramid(4)]
    assert sizes[-1] == pytest.approx(grid.voxel_size) and sizes[0] == pytest.approx(tuple(8 * s for s in grid.voxel_size))


def test_transformer_branch_shapes_and_gradients():
    torch.manual_seed(0)
    cfg = tiny_config("model.nerf.enabled=false")
    model, crit = build_model(cfg), build_criterion(cfg)
    batch = tiny_batch()
    out = model(batch)
    grids = [lv.prediction.grid.shape for lv in out.levels]
    assert grids == [(4, 4, 1), (8, 8, 2), (16, 16, 4), (32, 32, 8)]
    assert out.levels[0].queries.size == 2 * 16  # V1 dense
    for lv in out.levels:
        assert lv.prediction.logits.shape == (lv.queries.size, 17)
    assert out.labels().shape == (2, 32, 32, 8)
    losses = crit(out, batch)
    assert set(losses) >= {"ce_1", "ce_2", "ce_3", "ce_4", "loss_exp", "total"}
    losses["total"].backward()
    no_grad = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or not torch.isfinite(p.grad).all())]
    assert no_grad == []


def test_degenerate_no_query_selected_predicts_empty():
    torch.manual_seed(0)
    cfg = tiny_config("model.nerf.enabled=false", "model.transformer.threshold=1.0")
    model = build_model(cfg)
    head = model.transformer[0].head.net[-1]
    with torch.no_grad():  # V1 says "empty" everywhere -> no child proposals
        head.weight.zero_()
        head.bias.zero_()
        head.bias[0] = 50.0
    batch = tiny_batch()
    out = model(batch)
    assert [lv.queries.size for lv in out.levels[1:]] == [0, 0, 0]
    assert int(out.labels().count_nonzero()) == 0
    loss = build_criterion(cfg)(out, batch)["total"]
    assert torch.isfinite(loss)
    loss.backward()


def test_degenerate_every_voxel_selected():
    torch.manual_seed(0)
    cfg = tiny_config("model.nerf.enabled=false", "model.transformer.threshold=0.0001")
    model = build_model(cfg)
    head = model.transformer[0].head.net[-1]
    with torch.no_grad():
        head.weight.zero_()
        head.bias.zero_()
        head.bias[4] = 50.0  # "car" everywhere
    out = model(tiny_batch(batch_size=1))
    assert out.levels[-1].queries.size == 32 * 32 * 8


# ------------------------------------------------------------------ per-level plans (one re-batching plan per level)
def test_sca_with_the_level_plan_equals_sca_building_its_own():
    from hybridocc.model.transformer import RebatchPlan

    torch.manual_seed(0)
    sca = SpatialCrossAttention(8, num_heads=2, num_levels=1, num_points=2, dropout=0.0)
    m, n, b = 30, 3, 2
    query, qbatch = torch.randn(m, 8), torch.randint(0, b, (m,)).sort().values
    ref, visible = torch.rand(m, n, 2), torch.rand(m, n) > 0.4
    value = torch.randn(b, n, 5 * 7, 8)
    own = sca(query, qbatch, ref, visible, value, torch.tensor([[5, 7]]), b)  # tensor shapes: read once
    plan = RebatchPlan.build(qbatch, ref, visible, n, b)
    shared = sca(query, qbatch, None, None, value, ((5, 7),), b, plan=plan)
    assert torch.equal(own, shared)
    with pytest.raises(ValueError, match="plan is for"):
        sca(query[:5], qbatch[:5], None, None, value, ((5, 7),), b, plan=plan)


def test_sca_when_no_camera_sees_any_query_adds_only_the_projection_bias():
    sca = _identity_sca(3)
    with torch.no_grad():
        sca.output_proj.bias.copy_(torch.tensor([1.0, 2.0, 3.0]))
    query = torch.randn(4, 3)
    out = sca(query, torch.zeros(4, dtype=torch.long), torch.rand(4, 2, 2), torch.zeros(4, 2, dtype=torch.bool),
              torch.randn(1, 2, 6, 3), ((2, 3),), 1)
    torch.testing.assert_close(out, query + torch.tensor([1.0, 2.0, 3.0]))


def test_deform_offsets_are_normalised_per_level_as_with_a_shape_tensor():
    """MSDeformableAttention3D divides the pixel offsets by (W_l, H_l) with Python divisors; the locations
    it samples equal those of the (L, 2) shape-tensor formula, also for 2 levels of different sizes."""
    from hybridocc.model.transformer.attention import MSDeformableAttention3D

    torch.manual_seed(0)
    attn = MSDeformableAttention3D(8, num_heads=2, num_levels=2, num_points=3)
    with torch.no_grad():
        attn.sampling_offsets.weight.normal_()
    shapes = ((4, 6), (3, 5))
    seen = {}

    def spy(v, spatial_shapes, loc, w, chunk_size=None):
        seen["shapes"], seen["loc"] = spatial_shapes, loc
        return torch.zeros(loc.shape[0], loc.shape[1], 8)

    import hybridocc.model.transformer.attention as att

    real, att.ms_deform_attn = att.ms_deform_attn, spy
    try:
        query, reference = torch.randn(2, 5, 8), torch.rand(2, 5, 2)
        attn(query, reference, torch.randn(2, 4 * 6 + 3 * 5, 8), shapes)
    finally:
        att.ms_deform_attn = real
    offsets = attn.sampling_offsets(query).view(2, 5, 2, 2, 3, 2)
    normaliser = torch.tensor([[6.0, 4.0], [5.0, 3.0]])  # (W_l, H_l)
    expect = reference[:, :, None, None, None, :] + offsets / normaliser[None, None, None, :, None, :]
    # x * (1 / W) instead of x / W: equal to float rounding
    assert [tuple(s) for s in seen["shapes"]] == list(shapes) and torch.allclose(seen["loc"], expect, rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="2 feature levels"):
        attn(query, reference, torch.randn(2, 24, 8), ((4, 6),))


def test_a_level_rebatches_once_and_builds_one_rulebook_for_all_its_layers(monkeypatch):
    """3 SCA layers with sparse convs at V4: one visibility re-batching, one rulebook (6 convs share it);
    the rulebook cache is dropped after a no-grad forward."""
    import hybridocc.model.transformer.attention as att
    import hybridocc.ops.sparse_conv as sc

    calls = {"rebatch": 0, "rulebook": 0}

    def counted(name, fn):
        def wrapper(*args, **kwargs):
            calls[name] += 1
            return fn(*args, **kwargs)
        return wrapper

    monkeypatch.setattr(att, "rebatch_visible", counted("rebatch", att.rebatch_visible))
    monkeypatch.setattr(sc, "build_subm_rulebook", counted("rulebook", sc.build_subm_rulebook))
    torch.manual_seed(0)
    cfg = tiny_config("model.nerf.enabled=false", "model.transformer.num_layers=[1, 1, 1, 3]",
                      "runtime.conv_backend=torch")
    model = build_model(cfg)
    batch = tiny_batch()
    feats = model.encoder(batch.images)
    level, prev_level = model.transformer[3], model.transformer[2]
    coarse = QuerySet.from_mask(torch.rand(2, *prev_level.grid.shape) > 0.7, prev_level.grid)
    qs = QuerySet.from_mask(select_children(coarse.to_mask(), level.grid), level.grid)
    prev = (torch.randn(coarse.size, prev_level.dim), coarse)
    feat, logits = level(feats[3], qs, batch.views, prev)
    assert calls == {"rebatch": 1, "rulebook": 1} and logits.shape == (qs.size, 17)
    assert qs._cache  # kept for backward (a checkpointed layer recomputes with it)
    with torch.no_grad():
        again, _ = level(feats[3].detach(), qs, batch.views, prev)
    assert qs._cache == {}
    torch.testing.assert_close(again, feat.detach())


@pytest.mark.parametrize("chunk", [32768, 7])
def test_packed_sca_equals_the_padded_batch_values_and_gradients(chunk):
    """The unpadded (camera-mosaic) attention gives the padded (B·N, max visible) batch's values and
    gradients (float64), with offsets that throw many points beyond their own map (they must read zeros,
    not the neighbouring map of the mosaic), two levels, two batch elements and a camera that sees nothing."""
    torch.manual_seed(0)
    dt = torch.float64
    sca = SpatialCrossAttention(8, num_heads=2, num_levels=2, num_points=3, dropout=0.0, chunk_size=chunk).to(dt)
    with torch.no_grad():
        sca.deform.sampling_offsets.weight.normal_(0, 2.0)
        sca.deform.sampling_offsets.bias.normal_(0, 6.0)  # pixels on 5x7 and 3x4 maps
    m, n, b = 60, 3, 2
    query = torch.randn(m, 8, dtype=dt, requires_grad=True)
    qbatch = torch.randint(0, b, (m,)).sort().values
    ref, visible = torch.rand(m, n, 2, dtype=dt) * 1.2 - 0.1, torch.rand(m, n) > 0.4
    visible[:, 1] &= qbatch != 1  # group 1·3 + 1 is empty
    value = torch.randn(b, n, 5 * 7 + 3 * 4, 8, dtype=dt, requires_grad=True)
    plan = RebatchPlan.build(qbatch, ref, visible, n, b)
    assert torch.equal(plan.pair_group, plan.pair_group.sort().values)  # sorted by group
    padded = assert_packed_equals_padded(sca, query, qbatch, value, ((5, 7), (3, 4)), b, plan)
    assert (padded - query).abs().amax() > 0.1  # the attention did something


def test_packed_attention_rejects_bad_pair_shapes():
    from hybridocc.model.transformer.attention import MSDeformableAttention3D

    attn = MSDeformableAttention3D(8, num_heads=2)
    with pytest.raises(ValueError, match="forward_packed"):
        attn.forward_packed(torch.randn(4, 8), torch.rand(4, 3), torch.zeros(4, dtype=torch.long),
                            torch.randn(2, 6, 8), ((2, 3),))


def test_conv_depth_one_is_the_first_half_of_the_two_conv_block():
    """model.transformer.conv_depth: with the first conv and norm shared, a depth-1 block (sparse and dense)
    returns x + relu(norm(conv(x))), the depth-2 block's intermediate plus the residual; depth 1's parameter
    names are a subset of depth 2's (a checkpoint loads with strict=False); other depths are refused; the
    builder gives each level its depth."""
    from hybridocc.model.transformer.layers import DenseConvBlock, SparseConvBlock

    torch.manual_seed(0)
    grid = VoxelGrid((-4.0, -4.0, -1.0), (4.0, 4.0, 1.0), (4, 4, 2))
    qs = QuerySet.from_mask(torch.rand(2, *grid.shape) > 0.5, grid)
    x = torch.randn(qs.size, 8)
    two, one = SparseConvBlock(8, "torch", depth=2), SparseConvBlock(8, "torch", depth=1)
    assert set(one.state_dict()) == {"conv1.weight", "norm1.weight", "norm1.bias"} < set(two.state_dict())
    one.load_state_dict(two.state_dict(), strict=False)
    half = torch.relu(two.norm1(two.conv1(qs.sparse_voxels(x)).features))
    torch.testing.assert_close(one(x, qs), x + half)
    assert not torch.allclose(two(x, qs), x + half)

    dense_qs = QuerySet.dense(grid, 2, x.device)
    xd = torch.randn(dense_qs.size, 8)
    d2, d1 = DenseConvBlock(8, depth=2), DenseConvBlock(8, depth=1)
    assert set(d1.state_dict()) < set(d2.state_dict())
    d1.load_state_dict(d2.state_dict(), strict=False)
    vol = xd.view(2, *grid.shape, 8).permute(0, 4, 1, 2, 3)
    ref = d2.net[:3](vol).permute(0, 2, 3, 4, 1).reshape(-1, 8)
    torch.testing.assert_close(d1(xd, dense_qs), xd + ref)
    with pytest.raises(ValueError, match="conv_depth"):
        SparseConvBlock(8, depth=3)

    cfg = tiny_config("model.nerf.enabled=false", "model.transformer.conv_depth=[1, 2, 2, 1]")
    model = build_model(cfg)
    assert [len(lvl.layers[0].conv.net) if lvl.dense else lvl.layers[0].conv.depth
            for lvl in model.transformer] == [3, 2, 2, 1]
