"""ms_deform_attn: hand-computed facts, fast path vs explicit reference, gradients, chunking, init."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from hybridocc.ops import default_chunk_size, deform_attn_init_, ms_deform_attn, ms_deform_attn_reference

SHAPES = torch.tensor([[5, 7], [3, 4], [2, 9]])  # three non-square levels of different sizes
IMPLS = [ms_deform_attn, ms_deform_attn_reference]


def _random_inputs(b=2, q=13, m=3, d=4, p=3, shapes=SHAPES, dtype=torch.float64, seed=0, grad=False):
    g = torch.Generator().manual_seed(seed)
    s = int((shapes[:, 0] * shapes[:, 1]).sum())
    n_levels = shapes.shape[0]
    value = torch.randn(b, s, m, d, generator=g, dtype=dtype)
    loc = torch.rand(b, q, m, n_levels, p, 2, generator=g, dtype=dtype) * 1.6 - 0.3  # some outside [0, 1]
    weights = torch.rand(b, q, m, n_levels, p, generator=g, dtype=dtype)
    if grad:
        for t in (value, loc, weights):
            t.requires_grad_(True)
    return value, shapes, loc, weights


def _one_level(h, w, values):
    """value (1, H*W, 1, 1) from an (H, W) table."""
    return torch.tensor(values, dtype=torch.float64).reshape(1, h * w, 1, 1)


def _query(points_xy):
    """sampling locations (1, Q, 1, 1, 1, 2) and unit weights (1, Q, 1, 1, 1)."""
    loc = torch.tensor(points_xy, dtype=torch.float64).reshape(1, -1, 1, 1, 1, 2)
    return loc, torch.ones(loc.shape[:-1], dtype=torch.float64)


# ----------------------------------------------------------------------------- facts by hand
@pytest.mark.parametrize("impl", IMPLS)
def test_pixel_centres_midpoints_and_borders(impl):
    # 2 x 3 map, row-major: [[1, 2, 3], [4, 5, 6]]; pixel (h, w) centre at ((w + .5) / 3, (h + .5) / 2)
    value = _one_level(2, 3, [[1, 2, 3], [4, 5, 6]])
    shapes = torch.tensor([[2, 3]])
    points = [
        (0.5 / 3, 0.25),   # centre of (0, 0) -> 1
        (2.5 / 3, 0.75),   # centre of (1, 2) -> 6
        (1.0 / 3, 0.25),   # between (0, 0) and (0, 1) -> 1.5
        (1.5 / 3, 0.5),    # between rows 0 and 1 at column 1 -> 3.5
        (0.0, 0.25),       # left border, pixel x = -0.5: half of (0, 0) with zero padding -> 0.5
        (1.0, 0.75),       # right border: half of (1, 2) -> 3
        (0.0, 0.0),        # top-left corner: a quarter of (0, 0) -> 0.25
        (1.5, 0.5),        # far outside -> 0
        (-0.4, -0.2),      # far outside -> 0
    ]
    expected = [1.0, 6.0, 1.5, 3.5, 0.5, 3.0, 0.25, 0.0, 0.0]
    loc, w = _query(points)
    out = impl(value, shapes, loc, w)
    assert out.shape == (1, len(points), 1)
    torch.testing.assert_close(out.flatten(), torch.tensor(expected, dtype=torch.float64), rtol=0, atol=1e-12)


@pytest.mark.parametrize("impl", IMPLS)
def test_levels_heads_points_and_weights_combine_as_documented(impl):
    # level 0: 1 x 2 map; level 1: 2 x 1 map. Head 0 and head 1 hold different values, D = 2.
    shapes = torch.tensor([[1, 2], [2, 1]])
    value = torch.zeros(1, 4, 2, 2, dtype=torch.float64)
    value[0, 0:2, 0] = torch.tensor([[1.0, 10.0], [2.0, 20.0]])      # level 0, head 0, (w, d)
    value[0, 2:4, 0] = torch.tensor([[100.0, 1000.0], [200.0, 2000.0]])  # level 1, head 0, (h, d)
    value[0, :, 1] = 7.0                                             # head 1: constant 7 everywhere
    # one query, 2 points per level: level 0 points at w=0 and w=1 centres, level 1 at h=1 centre twice
    loc = torch.zeros(1, 1, 2, 2, 2, 2, dtype=torch.float64)
    loc[..., 0, 0, :] = torch.tensor([0.25, 0.5])
    loc[..., 0, 1, :] = torch.tensor([0.75, 0.5])
    loc[..., 1, :, :] = torch.tensor([0.5, 0.75])
    a = torch.zeros(1, 1, 2, 2, 2, dtype=torch.float64)
    a[..., 0, 0], a[..., 0, 1], a[..., 1, 0], a[..., 1, 1] = 0.5, 0.25, 0.125, 0.125
    out = impl(value, shapes, loc, a)
    head0 = 0.5 * torch.tensor([1.0, 10.0]) + 0.25 * torch.tensor([2.0, 20.0]) + 0.25 * torch.tensor([200.0, 2000.0])
    head1 = torch.tensor([7.0, 7.0])  # weights sum to 1
    torch.testing.assert_close(out[0, 0], torch.cat([head0, head1]).double(), rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- fast vs reference
def test_fast_matches_reference_float64():
    inputs = _random_inputs()
    fast = ms_deform_attn(*inputs)
    ref = ms_deform_attn_reference(*inputs)
    assert fast.shape == (2, 13, 3 * 4)
    assert (inputs[2] < 0).any() and (inputs[2] > 1).any()
    torch.testing.assert_close(fast, ref, rtol=0, atol=1e-10)
    assert ref.abs().max() > 0.1  # not a vacuous comparison


def test_gradients_match_reference():
    fast_in = _random_inputs(grad=True, seed=1)
    ref_in = _random_inputs(grad=True, seed=1)
    g = torch.Generator().manual_seed(5)
    upstream = torch.randn(2, 13, 12, generator=g, dtype=torch.float64)
    (ms_deform_attn(*fast_in) * upstream).sum().backward()
    (ms_deform_attn_reference(*ref_in) * upstream).sum().backward()
    for i in (0, 2, 3):  # value, sampling_locations, attention_weights
        assert ref_in[i].grad.abs().max() > 0
        torch.testing.assert_close(fast_in[i].grad, ref_in[i].grad, rtol=0, atol=1e-9)


def test_gradcheck_fast_path():
    shapes = torch.tensor([[3, 4], [2, 3]])
    inputs = _random_inputs(b=1, q=3, m=2, d=2, p=2, shapes=shapes, seed=2, grad=True)
    fn = lambda v, loc, w: ms_deform_attn(v, shapes, loc, w, chunk_size=2)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (inputs[0], inputs[2], inputs[3]), eps=1e-6, atol=1e-7)


# ----------------------------------------------------------------------------- chunking
@pytest.mark.parametrize("chunk", [1, 4, 13, 100])
def test_chunked_equals_unchunked_with_gradients(chunk):
    a_in = _random_inputs(grad=True, seed=3)
    b_in = _random_inputs(grad=True, seed=3)
    out_a = ms_deform_attn(*a_in, chunk_size=10_000)
    out_b = ms_deform_attn(*b_in, chunk_size=chunk)
    torch.testing.assert_close(out_b, out_a, rtol=0, atol=1e-12)
    out_a.square().sum().backward()
    out_b.square().sum().backward()
    for i in (0, 2, 3):
        torch.testing.assert_close(b_in[i].grad, a_in[i].grad, rtol=0, atol=1e-11)


def test_checkpointed_chunks_give_same_gradients():
    a_in = _random_inputs(grad=True, seed=4)
    b_in = _random_inputs(grad=True, seed=4)
    ms_deform_attn(*a_in, chunk_size=5).sum().backward()
    ms_deform_attn(*b_in, chunk_size=5, checkpoint=True).sum().backward()
    for i in (0, 2, 3):
        torch.testing.assert_close(b_in[i].grad, a_in[i].grad, rtol=0, atol=1e-11)


def test_default_chunk_size_respects_budget():
    # realistic: 6 cameras, 8 heads, 32 ch/head, 1 level, 4 points, float32
    per_query = 6 * 8 * 32 * 1 * 4 * 4
    chunk = default_chunk_size(6, 8, 32, 1, 4, torch.float32)
    assert chunk * per_query <= 256 * 2 ** 20 < (chunk + 1) * per_query
    assert default_chunk_size(1024, 64, 256, 4, 8) == 1  # never zero


def test_float32_close_to_float64_and_empty_queries():
    inputs64 = _random_inputs(seed=6)
    inputs32 = [t.float() if t.is_floating_point() else t for t in inputs64]
    torch.testing.assert_close(ms_deform_attn(*inputs32).double(), ms_deform_attn(*inputs64), rtol=0, atol=1e-5)
    v, s, loc, w = inputs64
    out = ms_deform_attn(v, s, loc[:, :0], w[:, :0])
    assert out.shape == (2, 0, 12)
    # spatial_shapes given as a plain list works too
    torch.testing.assert_close(ms_deform_attn(v, SHAPES.tolist(), loc, w), ms_deform_attn(v, s, loc, w))


# ----------------------------------------------------------------------------- validation
@pytest.mark.parametrize("impl", IMPLS)
def test_bad_inputs_raise_clear_errors(impl):
    v, s, loc, w = _random_inputs()
    with pytest.raises(ValueError, match="sum\\(H\\*W\\)"):
        impl(v[:, :-1], s, loc, w)
    with pytest.raises(ValueError, match="L=3"):
        impl(v, s, loc[:, :, :, :2], w[:, :, :, :2])
    with pytest.raises(ValueError, match="attention_weights"):
        impl(v, s, loc, w[..., :1])
    with pytest.raises(ValueError, match="value"):
        impl(v[0], s, loc, w)
    with pytest.raises(ValueError, match="integer"):
        impl(v, s.double(), loc, w)
    with pytest.raises(ValueError, match="positive"):
        impl(v, torch.tensor([[0, 5]]), loc, w)
    with pytest.raises(ValueError, match="sampling_locations"):
        impl(v, s, loc[..., :1], w)
    with pytest.raises(ValueError, match="sampling_locations"):
        impl(v[:1], s, loc, w)
    with pytest.raises(ValueError, match="floating"):
        impl(v, s, loc, w.long())
    if impl is ms_deform_attn:
        with pytest.raises(ValueError, match="chunk_size"):
            impl(v, s, loc, w, chunk_size=0)


# ----------------------------------------------------------------------------- init
def test_deform_attn_init_directions_and_zeros():
    heads, levels, points, c = 8, 3, 4, 16
    offsets = nn.Linear(c, heads * levels * points * 2)
    weights = nn.Linear(c, heads * levels * points)
    deform_attn_init_(offsets, weights, heads, levels, points)
    assert offsets.weight.abs().max() == 0 and weights.weight.abs().max() == 0 and weights.bias.abs().max() == 0
    b = offsets.bias.detach().view(heads, levels, points, 2).double()
    # 8 heads at 45 degree steps, scaled onto the unit square (diagonals become (+-1, +-1))
    expected_dirs = {0: (1, 0), 1: (1, 1), 2: (0, 1), 3: (-1, 1), 4: (-1, 0), 5: (-1, -1), 6: (0, -1), 7: (1, -1)}
    for m, (dx, dy) in expected_dirs.items():
        for p in range(points):
            for lvl in range(levels):
                torch.testing.assert_close(b[m, lvl, p], torch.tensor([dx, dy], dtype=torch.float64) * (p + 1),
                                           rtol=0, atol=1e-6)
    # uniform attention after the softmax; every point's offset has Chebyshev length p + 1
    x = torch.randn(5, c)
    probs = weights(x).view(5, heads, levels * points).softmax(-1)
    torch.testing.assert_close(probs, torch.full_like(probs, 1.0 / (levels * points)))
    cheb = b.abs().amax(-1)
    torch.testing.assert_close(cheb, torch.arange(1, points + 1).double().expand_as(cheb), rtol=0, atol=1e-6)
    # an odd head count: head 1 of 3 is at 120 degrees -> (cos, sin) / max(|cos|, |sin|)
    o3, w3 = nn.Linear(c, 3 * 1 * 1 * 2), nn.Linear(c, 3)
    deform_attn_init_(o3, w3, 3, 1, 1)
    ang = 2 * math.pi / 3
    direction = torch.tensor([math.cos(ang), math.sin(ang)])
    torch.testing.assert_close(o3.bias.detach().view(3, 2)[1], direction / direction.abs().max())


def test_deform_attn_init_rejects_wrong_layer_sizes():
    with pytest.raises(ValueError, match="sampling_offsets"):
        deform_attn_init_(nn.Linear(4, 10), nn.Linear(4, 8), 2, 2, 2)
    with pytest.raises(ValueError, match="attention_weights"):
        deform_attn_init_(nn.Linear(4, 16), nn.Linear(4, 7), 2, 2, 2)


def test_many_tokens_and_heads_first_value_layout():
    # S = 9*11 + 5*6 = 129 tokens spans several blocks of the CPU transpose; a value that is a view of
    # (B, M, D, S) memory takes the no-copy path. Both must match the reference, gradients included.
    shapes = torch.tensor([[9, 11], [5, 6]])
    v, _, loc, w = _random_inputs(q=7, shapes=shapes, seed=8)
    ref = ms_deform_attn_reference(v, shapes, loc, w)
    torch.testing.assert_close(ms_deform_attn(v, shapes, loc, w), ref, rtol=0, atol=1e-10)
    base = v.permute(0, 2, 3, 1).contiguous().requires_grad_(True)  # (B, M, D, S)
    view = base.permute(0, 3, 1, 2)  # (B, S, M, D), not contiguous
    out = ms_deform_attn(view, shapes, loc, w)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-10)
    dense_v = v.clone().requires_grad_(True)
    g = torch.randn_like(out)
    (out * g).sum().backward()
    (ms_deform_attn(dense_v, shapes, loc, w) * g).sum().backward()
    torch.testing.assert_close(base.grad.permute(0, 3, 1, 2), dense_v.grad, rtol=0, atol=1e-12)


def test_python_shapes_need_no_host_read(monkeypatch):
    """spatial_shapes as Python pairs: no read-back; as a tensor: the one tolist, same result."""
    g = torch.Generator().manual_seed(0)
    shapes = [(3, 4), (2, 2)]
    value = torch.randn(1, 16, 2, 3, generator=g)
    loc = torch.rand(1, 5, 2, 2, 2, 2, generator=g)
    w = torch.rand(1, 5, 2, 2, 2, generator=g)
    reads = []
    real = torch.Tensor.tolist
    monkeypatch.setattr(torch.Tensor, "tolist", lambda self: reads.append(1) or real(self))
    from_list = ms_deform_attn(value, shapes, loc, w)
    assert reads == []
    from_tensor = ms_deform_attn(value, torch.tensor(shapes), loc, w)
    assert len(reads) == 1 and torch.equal(from_list, from_tensor)


def test_transpose12_equals_plain_transpose_values_and_gradients():
    from hybridocc.ops.ms_deform_attn import _TRANSPOSE_BLOCK, transpose12

    torch.manual_seed(0)
    s = 2 * _TRANSPOSE_BLOCK + 7  # several blocks and a partial last one
    x = torch.randn(2, s, 5, dtype=torch.float64, requires_grad=True)
    y = transpose12(x)
    assert y.shape == (2, 5, s) and y.is_contiguous()
    assert torch.equal(y, x.transpose(1, 2))
    g = torch.randn(2, 5, s, dtype=torch.float64)
    (gx,) = torch.autograd.grad(y, x, g)
    assert torch.equal(gx, g.transpose(1, 2))
    # memory already laid out as (B, C, S): a view, no copy
    z = torch.randn(2, 5, s).transpose(1, 2)
    assert transpose12(z).data_ptr() == z.data_ptr()
