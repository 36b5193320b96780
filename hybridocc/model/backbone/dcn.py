"""Modulated deformable convolution (DCNv2, Zhu et al. 2019) with mmcv's ``ModulatedDeformConv2dPack``
semantics and parameter names, so the DCN layers of mmdet checkpoints (FCOS3D's R101-DCN) load as they are.

Module layout (state_dict names as mmcv's): ``weight`` (C_out, C_in / groups, kh, kw), optional ``bias``,
and ``conv_offset`` = a plain ``nn.Conv2d(C_in, deform_groups * 3 * kh * kw, k, stride, padding, dilation)``
with bias, zero-initialised (so a fresh module samples the regular grid with mask 0.5).

forward(x): ``out = conv_offset(x)``; its channels are [o1 | o2 | m] in three equal chunks; the offsets
are ``cat(o1, o2)`` = the first 2·G·K channels, the mask is ``sigmoid(m)`` = the last G·K channels
(K = kh·kw, G = deform_groups). Offset channel layout (mmcv's kernel and torchvision's, identical):
for deform group g and kernel location k = i·kw + j (row-major), channel ``g·2K + 2k`` is the row
offset dy and ``g·2K + 2k + 1`` the column offset dx; mask channel ``g·K + k``. Output pixel (oy, ox)
samples input position (oy·s - p + i·d + dy, ox·s - p + j·d + dx) bilinearly, zero outside the map
(a corner outside the image contributes 0), times the mask, then the ordinary convolution sum.

The sampling runs in :func:`modulated_deform_conv2d`: on CUDA ``torchvision.ops.deform_conv2d`` when
torchvision's compiled ops are loadable; on the CPU (and without them) a pure-PyTorch path of two library
ops, ``F.embedding_bag`` gathering the 4 weighted bilinear corners of every sample and ``F.conv2d`` with
kernel = stride on the gathered image (both multi-threaded; with it the R101-DCN forward at 928x1600 is
1.6x (fp32) / 1.9x (bf16) faster than with the ``F.grid_sample`` + matmul path it replaced). Both are checked against a
naive per-pixel reference and by gradcheck in ``tests/model/test_backbone.py``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hybridocc.model.backbone.fold import folded_weight_bias
from hybridocc.ops.bilinear import bilinear_taps

_TV_DEFORM: dict[str, object] = {}


def _torchvision_deform_conv2d():
    """``torchvision.ops.deform_conv2d`` when its compiled kernel is available here, else None."""
    if "fn" not in _TV_DEFORM:
        fn = None
        try:
            from hybridocc.compat import ensure_torchvision_ops

            if ensure_torchvision_ops() == "native":
                from torchvision.ops import deform_conv2d

                fn = deform_conv2d
        except Exception:  # a broken torchvision install: the pure-PyTorch path serves
            fn = None
        _TV_DEFORM["fn"] = fn
    return _TV_DEFORM["fn"]


def _pair(v) -> tuple[int, int]:
    return (int(v), int(v)) if isinstance(v, int) else (int(v[0]), int(v[1]))


def _bilinear_taps(offset: Tensor, mask: Tensor, h: int, w: int, kh: int, kw: int, stride, padding, dilation):
    """The 4 bilinear taps of every deformable sample, as rows of the input map.

    offset (B, 2·G·K, Ho, Wo) as (dy, dx) per kernel location; mask (B, G·K, Ho, Wo); the input map is
    (B, G, H, W) rows of C/G channels, row index ((b·G + g)·H + y)·W + x. Returns (index, weight), both
    (B, Ho, kh, Wo, kw, G, 4): the rows of the 4 corners (clamped into the map) and bilinear weight x mask,
    0 for a corner outside the map (mmcv's rule: each corner contributes only when it lies inside).
    Ordered so that the sampled rows, read in that order, are the image (B, Ho·kh, Wo·kw, C) whose
    (kh, kw)-strided convolution is the deformable one.
    """
    b, _, ho, wo = offset.shape
    k = kh * kw
    dg = offset.shape[1] // (2 * k)
    sh, sw = _pair(stride)
    ph, pw = _pair(padding)
    dh, dw = _pair(dilation)
    dev, dtype = offset.device, offset.dtype
    off = offset.reshape(b, dg, kh, kw, 2, ho, wo).permute(0, 5, 2, 6, 3, 1, 4)  # (B, Ho, kh, Wo, kw, G, 2)
    base_y = (torch.arange(ho, device=dev, dtype=dtype) * sh - ph)[:, None] + \
        (torch.arange(kh, device=dev, dtype=dtype) * dh)[None, :]  # (Ho, kh)
    base_x = (torch.arange(wo, device=dev, dtype=dtype) * sw - pw)[:, None] + \
        (torch.arange(kw, device=dev, dtype=dtype) * dw)[None, :]  # (Wo, kw)
    py = base_y[None, :, :, None, None, None] + off[..., 0]  # (B, Ho, kh, Wo, kw, G)
    px = base_x[None, None, None, :, :, None] + off[..., 1]
    m = mask.reshape(b, dg, kh, kw, ho, wo).permute(0, 4, 2, 5, 3, 1)
    rows, weight = bilinear_taps(py, px, h, w)  # (B, Ho, kh, Wo, kw, G, 4) rows of one (h, w) map
    bg = torch.arange(b, device=dev)[:, None] * dg + torch.arange(dg, device=dev)[None, :]  # (B, G): b·G + g
    bg = bg.reshape(b, 1, 1, 1, 1, dg, 1)
    return bg * (h * w) + rows, weight * m[..., None]


def deform_conv2d_torch(
    x: Tensor, offset: Tensor, weight: Tensor, bias: Tensor | None, stride, padding, dilation, mask: Tensor
) -> Tensor:
    """Pure-PyTorch modulated deformable conv, same contract as ``torchvision.ops.deform_conv2d``.

    x (B, C, H, W); offset (B, 2·G·K, Ho, Wo) as (dy, dx) per kernel location; mask (B, G·K, Ho, Wo);
    weight (O, C / groups, kh, kw); bias (O,) or None -> (B, O, Ho, Wo) in x's memory format. G (deform
    groups) and groups are read from the shapes as torchvision does.

    Two library ops: ``F.embedding_bag`` (mode sum, per-sample weights) gathers each sample's 4 bilinear
    corners (rows of C/G channels of the channels-last map) into the image (B, Ho·kh, Wo·kw, C) of all
    samples, kernel location (i, j) of output pixel (oy, ox) at (oy·kh + i, ox·kw + j); the convolution
    is then ``F.conv2d`` with kernel = stride = (kh, kw) on that image (im2col by layout). Both run
    multi-threaded, both have autograd (gradients reach x, the offsets through the bilinear weights, the
    mask and the weight). Under autocast the convolution takes the autocast dtype, as any conv; the
    sampling stays in x's dtype.
    """
    b, c, h, w = x.shape
    o, c_per_group, kh, kw = weight.shape
    k = kh * kw
    ho, wo = offset.shape[-2:]
    groups = c // c_per_group
    dg = offset.shape[1] // (2 * k)
    if (offset.shape[1] != 2 * dg * k or mask.shape[1] != dg * k or c % dg or c % c_per_group or o % groups
            or offset.shape[0] != b or tuple(mask.shape[-2:]) != (ho, wo) or mask.shape[0] != b):
        raise ValueError(
            f"deform_conv2d: inconsistent shapes x {tuple(x.shape)}, offset {tuple(offset.shape)}, "
            f"mask {tuple(mask.shape)}, weight {tuple(weight.shape)}"
        )
    pos = torch.float64 if x.dtype == torch.float64 else torch.float32  # pixel positions: never in 16 bits
    index, taps = _bilinear_taps(offset.to(pos), mask.to(pos), h, w, kh, kw, stride, padding, dilation)
    taps = taps.to(x.dtype)
    # rows of C/G contiguous channels: for an NCHW x with G = 1 the reshape would be a strided *view*
    # (stride 1 along the rows), which sends embedding_bag down its serial, zero-filled slow path (a stage-3 layer 1.4x slower)
    table = x.reshape(b, dg, c // dg, h, w).permute(0, 1, 3, 4, 2).reshape(b * dg * h * w, c // dg).contiguous()
    rows = F.embedding_bag(index.reshape(-1, 4), table, per_sample_weights=taps.reshape(-1, 4), mode="sum")
    image = rows.reshape(b, ho * kh, wo * kw, c).permute(0, 3, 1, 2)  # channels-last strides
    out = F.conv2d(image, weight, bias, stride=(kh, kw), groups=groups)
    fmt = torch.channels_last if x.is_contiguous(memory_format=torch.channels_last) and c > 1 else \
        torch.contiguous_format
    return out.contiguous(memory_format=fmt)


def modulated_deform_conv2d(
    x: Tensor, offset: Tensor, mask: Tensor, weight: Tensor, bias: Tensor | None, stride, padding, dilation
) -> Tensor:
    """DCNv2 sampling + convolution (shapes as :func:`deform_conv2d_torch`). On CUDA torchvision's kernel
    when it is loadable; otherwise (and always on the CPU, where torchvision's im2col is one serial loop)
    :func:`deform_conv2d_torch`. Under autocast the sampling runs in float32 (as torchvision's autocast
    rule has it) and, on the pure-PyTorch path, the convolution in the autocast dtype, except when it
    trains on the CPU (there a bf16 conv's weight gradient is ~4.5x slower than a float32 one, see
    ``backbone._ConvFp32WeightGrad``): then all of it runs in float32 and returns float32."""
    dev = x.device.type
    fn = _torchvision_deform_conv2d() if dev == "cuda" else None
    autocast = torch.is_autocast_enabled(dev)
    cpu_training = dev == "cpu" and torch.is_grad_enabled() and weight.requires_grad
    if autocast and fn is None and not cpu_training:  # float32 sampling, the conv in the autocast dtype
        return deform_conv2d_torch(x.float(), offset.float(), weight, bias, stride, padding, dilation, mask.float())
    if autocast or x.dtype != weight.dtype:  # all of it in float32
        with torch.autocast(dev, enabled=False):
            return modulated_deform_conv2d(x.float(), offset.float(), mask.float(), weight.float(),
                                           None if bias is None else bias.float(), stride, padding, dilation)
    if fn is not None:
        return fn(x, offset, weight, bias, _pair(stride), _pair(padding), _pair(dilation), mask)
    return deform_conv2d_torch(x, offset, weight, bias, stride, padding, dilation, mask)


class ModulatedDeformConv2d(nn.Module):
    """mmcv ``ModulatedDeformConv2dPack`` (registered there as ``DCNv2``): module docstring.

    forward(x (B, C_in, H, W)) -> (B, C_out, Ho, Wo), Ho/Wo as for an ``nn.Conv2d`` of the same geometry.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | tuple[int, int] = 3,
        stride: int | tuple[int, int] = 1,
        padding: int | tuple[int, int] = 1,
        dilation: int | tuple[int, int] = 1,
        groups: int = 1,
        deform_groups: int = 1,
        bias: bool = False,
    ) -> None:
        super().__init__()
        if in_channels % groups or out_channels % groups or in_channels % deform_groups:
            raise ValueError(
                f"ModulatedDeformConv2d: channels ({in_channels} -> {out_channels}) must divide by groups={groups} "
                f"and in_channels by deform_groups={deform_groups}"
            )
        self.in_channels, self.out_channels = int(in_channels), int(out_channels)
        self.kernel_size = _pair(kernel_size)
        self.stride, self.padding, self.dilation = _pair(stride), _pair(padding), _pair(dilation)
        self.groups, self.deform_groups = int(groups), int(deform_groups)
        kh, kw = self.kernel_size
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels // groups, kh, kw))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.conv_offset = nn.Conv2d(
            in_channels, deform_groups * 3 * kh * kw, self.kernel_size, self.stride, self.padding, self.dilation,
            bias=True,
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """mmcv init: weight U(-1/sqrt(n), 1/sqrt(n)) with n = C_in·kh·kw, bias 0; conv_offset all zeros."""
        n = self.in_channels * self.kernel_size[0] * self.kernel_size[1]
        stdv = 1.0 / math.sqrt(n)
        with torch.no_grad():
            self.weight.uniform_(-stdv, stdv)
            if self.bias is not None:
                self.bias.zero_()
            self.conv_offset.weight.zero_()
            self.conv_offset.bias.zero_()

    @classmethod
    def from_conv(cls, conv: nn.Conv2d, deform_groups: int = 1) -> "ModulatedDeformConv2d":
        """A DCN with ``conv``'s geometry and weights (bias too) and a zero-initialised ``conv_offset``."""
        if conv.padding_mode != "zeros" or isinstance(conv.padding, str):
            raise ValueError(f"ModulatedDeformConv2d.from_conv: needs numeric zero padding, got {conv}")
        dcn = cls(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding, conv.dilation,
                  conv.groups, deform_groups, bias=conv.bias is not None)
        dcn = dcn.to(device=conv.weight.device, dtype=conv.weight.dtype)
        with torch.no_grad():
            dcn.weight.copy_(conv.weight)
            if conv.bias is not None:
                dcn.bias.copy_(conv.bias)
        return dcn

    def offsets_and_mask(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x -> (offset (B, 2·G·K, Ho, Wo) in (dy, dx) pairs, mask (B, G·K, Ho, Wo) in (0, 1))."""
        o1, o2, m = torch.chunk(self.conv_offset(x), 3, dim=1)
        return torch.cat((o1, o2), dim=1), torch.sigmoid(m)

    def forward(self, x: Tensor) -> Tensor:
        offset, mask = self.offsets_and_mask(x)
        weight, bias = folded_weight_bias(self)  # with the following BatchNorm when it is folded in
        return modulated_deform_conv2d(x, offset, mask, weight, bias, self.stride, self.padding, self.dilation)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
                f"padding={self.padding}, dilation={self.dilation}, groups={self.groups}, "
                f"deform_groups={self.deform_groups}, bias={self.bias is not None}")


__all__ = ["ModulatedDeformConv2d", "deform_conv2d_torch", "modulated_deform_conv2d"]
