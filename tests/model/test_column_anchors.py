"""``model.transformer.column_anchors``: extra reference points down each query's column (BEVFormer's pillar
anchors on SurroundOcc's voxel queries)."""

from __future__ import annotations

import pytest
import torch

from hybridocc.geometry import project_points
from hybridocc.model.build import build_criterion, build_model
from hybridocc.model.transformer import RebatchPlan, SpatialCrossAttention
from hybridocc.model.transformer.attention import MSDeformableAttention3D, project_queries
from hybridocc.ops import ms_deform_attn_reference
from tests.helpers.tiny import assert_packed_equals_padded, tiny_batch, tiny_config


def _random_attention(anchors: int, points: int = 3, levels: int = 2) -> MSDeformableAttention3D:
    torch.manual_seed(0)
    attn = MSDeformableAttention3D(8, num_heads=2, num_levels=levels, num_points=points, anchors=anchors).double()
    with torch.no_grad():
        attn.sampling_offsets.weight.normal_(0, 1.0)
        attn.attention_weights.weight.normal_(0, 1.0)
    return attn


def test_each_anchor_owns_its_points():
    """Locations by hand: point p of head m, level l sits at reference[a] + offset / (W_l, H_l), a = p // P;
    the attention equals the slow reference op at those locations, with the softmax over all D·P points."""
    d, p, shapes = 3, 2, ((5, 7), (3, 4))
    attn = _random_attention(d, p)
    g, lq = 2, 6
    query = torch.randn(g, lq, 8, dtype=torch.float64)
    reference = torch.rand(g, lq, d, 2, dtype=torch.float64)
    value = torch.randn(g, 5 * 7 + 3 * 4, 8, dtype=torch.float64)
    offsets = attn.sampling_offsets(query).view(g, lq, 2, 2, d * p, 2)
    logits = attn.attention_weights(query).view(g, lq, 2, 2 * d * p)
    weights = logits.softmax(-1).view(g, lq, 2, 2, d * p)
    locations = torch.empty_like(offsets)
    for lvl, (h, w) in enumerate(shapes):
        for k in range(d * p):
            locations[:, :, :, lvl, k, 0] = reference[:, :, k // p, None, 0] + offsets[:, :, :, lvl, k, 0] / w
            locations[:, :, :, lvl, k, 1] = reference[:, :, k // p, None, 1] + offsets[:, :, :, lvl, k, 1] / h
    v = attn.value_proj(value).view(g, -1, 2, 4)
    want = ms_deform_attn_reference(v, shapes, locations, weights)
    torch.testing.assert_close(attn(query, reference, value, shapes), want, atol=1e-12, rtol=1e-12)
    with pytest.raises(ValueError, match="built for 3 anchor"):
        attn(query, reference[:, :, 0], value, shapes)


def test_each_anchor_starts_from_the_one_anchor_pattern():
    one = MSDeformableAttention3D(8, num_heads=4, num_levels=2, num_points=3)
    three = MSDeformableAttention3D(8, num_heads=4, num_levels=2, num_points=3, anchors=3)
    assert three.num_points == 9 and three.sampling_offsets.out_features == 4 * 2 * 9 * 2
    base = one.sampling_offsets.bias.view(4, 2, 1, 3, 2)
    torch.testing.assert_close(three.sampling_offsets.bias.view(4, 2, 3, 3, 2), base.expand(4, 2, 3, 3, 2))
    with pytest.raises(ValueError, match="anchors must be >= 1"):
        MSDeformableAttention3D(8, num_heads=2, anchors=0)


def test_packed_equals_padded_with_anchors():
    """The camera-mosaic form with D anchors gives the padded batch's values and gradients (float64)."""
    torch.manual_seed(1)
    dt, d = torch.float64, 2
    sca = SpatialCrossAttention(8, num_heads=2, num_levels=2, num_points=2, dropout=0.0, anchors=d).to(dt)
    with torch.no_grad():
        sca.deform.sampling_offsets.weight.normal_(0, 2.0)
        sca.deform.sampling_offsets.bias.normal_(0, 6.0)
    m, n, b = 40, 3, 2
    query = torch.randn(m, 8, dtype=dt, requires_grad=True)
    qbatch = torch.randint(0, b, (m,)).sort().values
    ref, visible = torch.rand(m, n, d, 2, dtype=dt) * 1.2 - 0.1, torch.rand(m, n) > 0.4
    value = torch.randn(b, n, 5 * 7 + 3 * 4, 8, dtype=dt, requires_grad=True)
    plan = RebatchPlan.build(qbatch, ref, visible, n, b)
    assert plan.pair_ref.shape == (int(visible.sum()), d, 2) and plan.ref.shape[2:] == (d, 2)
    padded = assert_packed_equals_padded(sca, query, qbatch, value, ((5, 7), (3, 4)), b, plan)
    assert (padded - query).abs().amax() > 0.1  # the attention did something
    with pytest.raises(ValueError, match=r"reference \(V, 2, 2\)"):
        sca.deform.forward_packed(query[:3], ref[:3, 0, 0], torch.zeros(3, dtype=torch.long),
                                  value.reshape(b * n, -1, 8), ((5, 7), (3, 4)))


def test_project_queries_puts_the_anchors_down_the_column():
    batch = tiny_batch(batch_size=1)
    centers = torch.tensor([[0.0, 8.0, 0.5], [3.0, 10.0, 1.5]])
    qb = torch.zeros(2, dtype=torch.long)
    uv0, vis0 = project_queries(centers, qb, batch.views)
    uv, vis = project_queries(centers, qb, batch.views, (-1.8, 0.2))
    assert uv.shape == (2, uv0.shape[1], 3, 2) and torch.equal(vis, vis0)
    torch.testing.assert_close(uv[:, :, 0], uv0)
    column = torch.tensor([[[0.0, 8.0, -1.8], [0.0, 8.0, 0.2]], [[3.0, 10.0, -1.8], [3.0, 10.0, 0.2]]])
    want, _, _ = project_points(column, batch.views.grid2img[qb], batch.views.image_hw)  # (M, N, 2, 2)
    torch.testing.assert_close(uv[:, :, 1:], want.to(uv.dtype))
    front = vis[0].nonzero()[0, 0]
    assert uv[0, front, 1, 1] > uv[0, front, 0, 1]  # the ground point lies lower in the image


def test_model_with_anchors_trains_and_the_default_is_unchanged():
    torch.manual_seed(0)
    plain = build_model(tiny_config("model.nerf.enabled=false"))
    torch.manual_seed(0)
    cfg = tiny_config("model.nerf.enabled=false", "model.transformer.column_anchors=[-1.5]")
    model, crit = build_model(cfg), build_criterion(cfg)
    shapes = {k: v.shape for k, v in plain.state_dict().items()}
    grown = {k for k, v in model.state_dict().items() if v.shape != shapes[k]}
    assert set(model.state_dict()) == set(shapes)
    assert grown and all(k.endswith(("sampling_offsets.weight", "sampling_offsets.bias", "attention_weights.weight",
                                     "attention_weights.bias")) for k in grown)
    assert all(lv.column_anchors == (-1.5,) for lv in model.transformer)
    batch = tiny_batch()
    out = model(batch)
    crit(out, batch)["total"].backward()
    missing = [n for n, p in model.named_parameters()
               if p.requires_grad and (p.grad is None or not torch.isfinite(p.grad).all())]
    assert missing == []
    # the anchor's points read the images: moving the anchor changes the prediction
    model.eval()
    with torch.no_grad():
        a = model(batch).levels[-1].prediction.logits
        for lv in model.transformer:
            lv.column_anchors = (1.0,)
        b = model(batch).levels[-1].prediction.logits
    assert a.shape == b.shape and not torch.allclose(a, b)


@pytest.mark.parametrize("extra, match", [
    (["model.transformer.column_anchors=[-40.0]"], "outside the grid's z range"),
    (["model.transformer.column_anchors=[-1.0]", "model.arch=surroundocc"],
     "set model.transformer.column_anchors=\\[\\]"),
])
def test_column_anchors_refusals(extra, match):
    with pytest.raises(ValueError, match=match):
        build_model(tiny_config(*extra))


def test_column_anchors_are_not_read_without_the_transformer():
    model = build_model(tiny_config("model.transformer.enabled=false", "model.transformer.column_anchors=[-1.0]"))
    assert model.transformer is None
