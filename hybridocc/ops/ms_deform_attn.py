"""Multi-scale deformable attention (Deformable-DETR convention), pure PyTorch.

Shapes (B batch, S = sum_l H_l * W_l value tokens, M heads, D channels per head, Q queries, L levels,
P points per level):

- value (B, S, M, D): the L feature maps flattened row-major (index ``h * W_l + w``) and concatenated
  in level order.
- spatial_shapes (L, 2) integer: ``(H_l, W_l)`` of each level, a Python sequence of pairs or a tensor.
  The kernel needs them as Python ints (they set the split of ``value`` and the map sizes): a tensor is
  read back once per call (a device -> host sync on a GPU), so hot paths pass the Python pairs (the caller
  knows its feature maps' shapes; see ``hybridocc.model.transformer.attention.flatten_levels``).
- sampling_locations (B, Q, M, L, P, 2): ``(x, y)`` normalised by ``(W_l, H_l)``; ``(0, 0)`` is the
  top-left corner of the map and ``(1, 1)`` the bottom-right one. Values outside ``[0, 1]`` are allowed.
- attention_weights (B, Q, M, L, P): used as given (the caller applies the softmax).
- output (B, Q, M * D): heads concatenated, head-major.

Sampling is bilinear with zeros outside the map and ``align_corners=False``: the continuous pixel
coordinate of ``x`` is ``x * W - 0.5`` (pixel ``j`` has its centre at ``(j + 0.5) / W``).

:func:`ms_deform_attn` is the fast path (``F.grid_sample``, processed in chunks of queries so that
the sampled intermediate stays small); :func:`ms_deform_attn_reference` is the slow, explicit one
used by the tests. :func:`deform_attn_init_` is the Deformable-DETR initialisation of the two
linear layers that produce offsets and weights.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint as _checkpoint

from hybridocc.ops.graph import attach

# Budget for the sampled intermediate (B*M, D, Q_chunk, L*P) of one chunk, in bytes.
CHUNK_BYTES = 256 * 1024 * 1024


# ----------------------------------------------------------------------------- validation
def level_shapes(spatial_shapes: Tensor | Sequence[Sequence[int]]) -> list[tuple[int, int]]:
    """spatial_shapes (L, 2) -> [(H_l, W_l), ...] as Python ints (a tensor costs one host read)."""
    if isinstance(spatial_shapes, Tensor):
        if spatial_shapes.is_floating_point() or spatial_shapes.is_complex():
            raise ValueError(f"spatial_shapes: expected an integer tensor, got dtype {spatial_shapes.dtype}")
        rows = spatial_shapes.tolist()
    else:
        rows = [list(r) for r in spatial_shapes]
    if len(rows) == 0 or any(len(r) != 2 for r in rows):
        raise ValueError(f"spatial_shapes: expected shape (L, 2) with L >= 1, got {rows!r}")
    shapes = [(int(h), int(w)) for h, w in rows]
    if any(h < 1 or w < 1 for h, w in shapes):
        raise ValueError(f"spatial_shapes: every (H, W) must be positive, got {shapes}")
    return shapes


def _check_inputs(
    value: Tensor, spatial_shapes, sampling_locations: Tensor, attention_weights: Tensor
) -> tuple[list[tuple[int, int]], torch.dtype]:
    """Validate shapes; return the level shapes and the common floating dtype."""
    shapes = level_shapes(spatial_shapes)
    if value.dim() != 4:
        raise ValueError(f"value: expected (B, S, M, D), got shape {tuple(value.shape)}")
    b, s, m, d = value.shape
    expected_s = sum(h * w for h, w in shapes)
    if s != expected_s:
        raise ValueError(
            f"value: S = {s} tokens but spatial_shapes {shapes} give sum(H*W) = {expected_s}"
        )
    if sampling_locations.dim() != 6 or sampling_locations.shape[-1] != 2:
        raise ValueError(
            f"sampling_locations: expected (B, Q, M, L, P, 2), got shape {tuple(sampling_locations.shape)}"
        )
    lb, q, lm, ll, p, _ = sampling_locations.shape
    if (lb, lm, ll) != (b, m, len(shapes)):
        raise ValueError(
            f"sampling_locations: shape {tuple(sampling_locations.shape)} does not match "
            f"B={b}, M={m} (from value) and L={len(shapes)} (from spatial_shapes)"
        )
    if tuple(attention_weights.shape) != (b, q, m, len(shapes), p):
        raise ValueError(
            f"attention_weights: expected shape (B, Q, M, L, P) = {(b, q, m, len(shapes), p)}, "
            f"got {tuple(attention_weights.shape)}"
        )
    for name, t in (("value", value), ("sampling_locations", sampling_locations),
                    ("attention_weights", attention_weights)):
        if not t.is_floating_point():
            raise ValueError(f"{name}: expected a floating-point tensor, got dtype {t.dtype}")
        if t.device != value.device:
            raise ValueError(f"{name}: on {t.device}, but value is on {value.device}")
    dtype = torch.promote_types(torch.promote_types(value.dtype, sampling_locations.dtype),
                                attention_weights.dtype)
    return shapes, dtype


def default_chunk_size(batch: int, heads: int, dim: int, levels: int, points: int,
                       dtype: torch.dtype = torch.float32, budget_bytes: int = CHUNK_BYTES) -> int:
    """Queries per chunk so that the (B*M, D, Q_chunk, L*P) intermediate fits ``budget_bytes``."""
    per_query = batch * heads * dim * levels * points * torch.finfo(dtype).bits // 8
    return max(1, budget_bytes // max(1, per_query))


# ----------------------------------------------------------------------------- fast path
_TRANSPOSE_BLOCK = 64  # rows of S per block in the CPU transpose below


def _blocked_transpose(x: Tensor) -> Tensor:
    """x (B, S, C) -> contiguous (B, C, S). On CPU a plain transposing copy of a large tensor is
    ~3x slower than copying it in blocks of a few dozen rows (cache-friendly)."""
    if x.transpose(1, 2).is_contiguous():  # already stored as (B, C, S)
        return x.transpose(1, 2)
    if x.device.type != "cpu":
        return x.transpose(1, 2).contiguous()
    b, s, c = x.shape
    out = x.new_empty(b, c, s)
    with torch.no_grad():
        for start in range(0, s, _TRANSPOSE_BLOCK):
            out[:, :, start:start + _TRANSPOSE_BLOCK].copy_(x[:, start:start + _TRANSPOSE_BLOCK].transpose(1, 2))
    return out


class _Transpose12(torch.autograd.Function):
    """(B, S, C) -> contiguous (B, C, S) with the blocked copy both ways."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        return _blocked_transpose(x)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        return _blocked_transpose(grad)


def transpose12(x: Tensor) -> Tensor:
    """(B, S, C) -> contiguous (B, C, S), differentiable, with the cache-blocked copy forward and backward
    (the layout change the attention's value maps need; faster on CPU than ``x.transpose(1, 2).contiguous()``
    at the attention's shapes)."""
    return _Transpose12.apply(x)


def _split_levels(value: Tensor, shapes: list[tuple[int, int]]) -> list[Tensor]:
    """value (B, S, M, D) -> per level a (B*M, D, H_l, W_l) view of one (B, M*D, S) copy.

    The copy is skipped when ``value`` already is a view of memory laid out as (B, M, D, S)."""
    b, s, m, d = value.shape
    heads_first = transpose12(value.reshape(b, s, m * d))  # (B, M*D, S)
    maps = []
    for (h, w), chunk in zip(shapes, heads_first.split([h * w for h, w in shapes], dim=2)):
        maps.append(chunk.reshape(b * m, d, h, w))  # (B, M*D, HW) -> (B*M, D, H, W)
    return maps


def _attend_chunk(locations: Tensor, weights: Tensor, *maps: Tensor) -> Tensor:
    """One query chunk. locations (B, q, M, L, P, 2), weights (B, q, M, L, P),
    maps L x (B*M, D, H_l, W_l) -> (B, q, M*D).

    Points go before queries in the sampling grid, so the sampled tensor is (B*M, D, P, q) with q
    innermost and the weighted sum over P is P - 1 in-place ``addcmul_`` of contiguous (B*M, D, q) slices
    onto the first product: no (B*M, D, P, q) product is made. On the 2-core AVX-512 VM (2 threads,
    (48, 8, 4, 24000), the nuScenes V4 shape) 2.2x faster than ``linalg.vecdot`` over the P axis in float32
    (45 -> 20 ms) and 3.4x in bf16 (60 -> 18 ms); vecdot itself was ~1.5-2x faster than a product-then-sum
    over a trailing axis of length P. (In-place is autograd-safe: a product's backward reads its factors,
    not its result.)"""
    b, q, m, n_levels, p, _ = locations.shape
    d = maps[0].shape[1]
    # (B, q, M, L, P, 2) -> (B, M, L, P, q, 2) -> (B*M, L, P, q, 2), grid in [-1, 1]
    # one permuting copy (q inner), then the affine map in place on it (a fresh tensor: autograd-safe)
    grid = locations.permute(0, 2, 3, 4, 1, 5).clone(memory_format=torch.contiguous_format)
    grid = grid.mul_(2.0).sub_(1.0).view(b * m, n_levels, p, q, 2)
    w = weights.permute(0, 2, 3, 4, 1).reshape(b * m, n_levels, 1, p, q)
    out = None
    for lvl, fmap in enumerate(maps):
        sampled = F.grid_sample(fmap, grid[:, lvl], mode="bilinear", padding_mode="zeros",
                                align_corners=False)  # (B*M, D, P, q)
        wl = w[:, lvl]  # (B*M, 1, P, q)
        term = sampled[:, :, 0] * wl[:, :, 0]  # (B*M, D, q)
        for k in range(1, p):
            term.addcmul_(sampled[:, :, k], wl[:, :, k])
        out = term if out is None else out.add_(term)
    # (B*M, D, q) -> (B, M*D, q) -> (B, q, M*D)
    return out.view(b, m * d, q).transpose(1, 2)


def ms_deform_attn(
    value: Tensor,
    spatial_shapes: Tensor | Sequence[Sequence[int]],
    sampling_locations: Tensor,
    attention_weights: Tensor,
    *,
    chunk_size: int | None = None,
    checkpoint: bool = False,
) -> Tensor:
    """Multi-scale deformable attention; see the module docstring for shapes and conventions.

    value (B, S, M, D), spatial_shapes (L, 2), sampling_locations (B, Q, M, L, P, 2),
    attention_weights (B, Q, M, L, P) -> (B, Q, M*D).

    chunk_size: queries per chunk; default keeps the sampled (B*M, D, Q_chunk, L*P) intermediate
        under ~256 MB. Chunk outputs are concatenated, so autograd flows through every chunk.
    checkpoint: when gradients are needed, recompute each chunk's sampling in backward instead of
        keeping its intermediate alive (memory ~ one chunk instead of all of them, ~1 extra forward).
    """
    shapes, dtype = _check_inputs(value, spatial_shapes, sampling_locations, attention_weights)
    b, _, m, d = value.shape
    q, n_levels, p = sampling_locations.shape[1], len(shapes), sampling_locations.shape[4]
    if chunk_size is None:
        chunk_size = default_chunk_size(b, m, d, n_levels, p, dtype)
    elif int(chunk_size) < 1:
        raise ValueError(f"chunk_size: expected a positive number of queries, got {chunk_size}")
    chunk_size = int(chunk_size)
    if q == 0:  # nothing to sample; the empty result keeps the inputs' graph (zero gradients, ops.graph)
        return attach(value.new_zeros(b, 0, m * d, dtype=dtype), value, sampling_locations, attention_weights)

    maps = _split_levels(value.to(dtype), shapes)
    locations = sampling_locations.to(dtype)
    weights = attention_weights.to(dtype)
    use_ckpt = checkpoint and torch.is_grad_enabled() and (
        value.requires_grad or locations.requires_grad or weights.requires_grad)
    outputs = []
    for start in range(0, q, chunk_size):
        loc_c = locations[:, start:start + chunk_size]
        w_c = weights[:, start:start + chunk_size]
        if use_ckpt:
            outputs.append(_checkpoint(_attend_chunk, loc_c, w_c, *maps, use_reentrant=False))
        else:
            outputs.append(_attend_chunk(loc_c, w_c, *maps))
    return outputs[0] if len(outputs) == 1 else torch.cat(outputs, dim=1)


# ----------------------------------------------------------------------------- reference
def ms_deform_attn_reference(
    value: Tensor,
    spatial_shapes: Tensor | Sequence[Sequence[int]],
    sampling_locations: Tensor,
    attention_weights: Tensor,
) -> Tensor:
    """Slow explicit version of :func:`ms_deform_attn` (same signature and result).

    For every level and each of the 4 bilinear neighbours: pixel coordinates ``x * W - 0.5``,
    neighbour ``(floor(x) + dx, floor(y) + dy)``, weight ``(1 - |x - x_n|) * (1 - |y - y_n|)``, value
    looked up by flat index with an explicit zero when the neighbour lies outside the map.
    """
    shapes, dtype = _check_inputs(value, spatial_shapes, sampling_locations, attention_weights)
    b, _, m, d = value.shape
    q, p = sampling_locations.shape[1], sampling_locations.shape[4]
    value = value.to(dtype)
    out = value.new_zeros(b, q, m, d)
    bi = torch.arange(b, device=value.device).view(b, 1, 1, 1)
    mi = torch.arange(m, device=value.device).view(1, 1, m, 1)
    start = 0
    for lvl, (h, w) in enumerate(shapes):
        level_value = value[:, start:start + h * w]  # (B, HW, M, D)
        start += h * w
        px = sampling_locations[:, :, :, lvl, :, 0].to(dtype) * w - 0.5  # (B, Q, M, P)
        py = sampling_locations[:, :, :, lvl, :, 1].to(dtype) * h - 0.5
        a = attention_weights[:, :, :, lvl, :].to(dtype)
        x0 = torch.floor(px)
        y0 = torch.floor(py)
        for dx in (0, 1):
            for dy in (0, 1):
                xn = x0 + dx
                yn = y0 + dy
                bilinear = (1.0 - (px - xn).abs()) * (1.0 - (py - yn).abs())
                inside = (xn >= 0) & (xn <= w - 1) & (yn >= 0) & (yn <= h - 1)
                flat = (yn.clamp(0, h - 1) * w + xn.clamp(0, w - 1)).long()  # (B, Q, M, P)
                picked = level_value[bi, flat, mi]  # (B, Q, M, P, D)
                coef = torch.where(inside, bilinear * a, torch.zeros_like(a))
                out = out + (coef.unsqueeze(-1) * picked).sum(dim=3)
    return out.reshape(b, q, m * d)


# ----------------------------------------------------------------------------- initialisation
@torch.no_grad()
def deform_attn_init_(sampling_offsets: nn.Linear, attention_weights: nn.Linear,
                      num_heads: int, num_levels: int, num_points: int) -> None:
    """Deformable-DETR initialisation, in place.

    sampling_offsets (C -> M*L*P*2, output viewed as (M, L, P, 2)): weight 0; bias for head m is the
    unit-square direction of angle 2*pi*m/M (scaled so max(|cos|, |sin|) = 1), times (p + 1) for
    point p, identical for every level. attention_weights (C -> M*L*P): weight 0, bias 0 (uniform
    after the softmax).
    """
    if min(num_heads, num_levels, num_points) < 1:
        raise ValueError(f"deform_attn_init_: heads/levels/points must be >= 1, got "
                         f"{num_heads}/{num_levels}/{num_points}")
    n = num_heads * num_levels * num_points
    if sampling_offsets.out_features != 2 * n:
        raise ValueError(f"sampling_offsets: out_features {sampling_offsets.out_features} != "
                         f"heads*levels*points*2 = {2 * n}")
    if attention_weights.out_features != n:
        raise ValueError(f"attention_weights: out_features {attention_weights.out_features} != "
                         f"heads*levels*points = {n}")
    if sampling_offsets.bias is None or attention_weights.bias is None:
        raise ValueError("deform_attn_init_: both linear layers need a bias")
    theta = torch.arange(num_heads, dtype=torch.float64) * (2.0 * math.pi / num_heads)
    direction = torch.stack([theta.cos(), theta.sin()], dim=-1)  # (M, 2)
    direction = direction / direction.abs().max(dim=-1, keepdim=True).values
    scale = torch.arange(1, num_points + 1, dtype=torch.float64).view(1, 1, num_points, 1)
    bias = direction.view(num_heads, 1, 1, 2) * scale  # (M, 1, P, 2)
    bias = bias.expand(num_heads, num_levels, num_points, 2)
    sampling_offsets.weight.zero_()
    sampling_offsets.bias.copy_(bias.reshape(-1).to(sampling_offsets.bias.dtype))
    attention_weights.weight.zero_()
    attention_weights.bias.zero_()
