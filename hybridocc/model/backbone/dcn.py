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

The sampling runs in :func:`modulated_deform_conv2d`: ``torchvision.ops.deform_conv2d`` when
torchvision's compiled ops are loadable, else an equivalent pure-PyTorch path (``F.grid_sample`` with
``align_corners=False`` + zero padding, which is exactly that bilinear rule, then a matmul). Both are
checked against a naive per-pixel reference in ``tests/model/test_backbone.py``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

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


def deform_conv2d_torch(
    x: Tensor, offset: Tensor, weight: Tensor, bias: Tensor | None, stride, padding, dilation, mask: Tensor
) -> Tensor:
    """Pure-PyTorch modulated deformable conv, same contract as ``torchvision.ops.deform_conv2d``.

    x (B, C, H, W); offset (B, 2·G·K, Ho, Wo) as (dy, dx) per kernel location; mask (B, G·K, Ho, Wo);
    weight (O, C / groups, kh, kw); bias (O,) or None -> (B, O, Ho, Wo). G (deform groups) and groups
    are read from the shapes as torchvision does.
    """
    b, c, h, w = x.shape
    o, c_per_group, kh, kw = weight.shape
    sh, sw = _pair(stride)
    ph, pw = _pair(padding)
    dh, dw = _pair(dilation)
    k = kh * kw
    ho, wo = offset.shape[-2:]
    groups = c // c_per_group
    dg = offset.shape[1] // (2 * k)
    if offset.shape[1] != 2 * dg * k or mask.shape[1] != dg * k or c % dg or c % c_per_group or o % groups:
        raise ValueError(
            f"deform_conv2d: inconsistent shapes x {tuple(x.shape)}, offset {tuple(offset.shape)}, "
            f"mask {tuple(mask.shape)}, weight {tuple(weight.shape)}"
        )
    dtype = x.dtype
    # base sampling positions (Ho, Wo, K) in input pixels
    ky, kx = torch.meshgrid(torch.arange(kh, device=x.device), torch.arange(kw, device=x.device), indexing="ij")
    oy = torch.arange(ho, device=x.device, dtype=dtype) * sh - ph
    ox = torch.arange(wo, device=x.device, dtype=dtype) * sw - pw
    base_y = oy[:, None, None] + (ky.reshape(-1) * dh).to(dtype)[None, None, :]  # (Ho, 1, K)
    base_x = ox[None, :, None] + (kx.reshape(-1) * dw).to(dtype)[None, None, :]  # (1, Wo, K)
    off = offset.reshape(b, dg, k, 2, ho, wo)
    py = base_y.permute(2, 0, 1)[None, None] + off[:, :, :, 0]  # (B, G, K, Ho, Wo)
    px = base_x.permute(2, 0, 1)[None, None] + off[:, :, :, 1]
    # grid_sample, align_corners=False: pixel centre p -> (2p + 1) / size - 1; zeros outside
    grid = torch.stack([(2 * px + 1) / w - 1, (2 * py + 1) / h - 1], dim=-1)  # (B, G, K, Ho, Wo, 2)
    grid = grid.reshape(b * dg, k * ho, wo, 2)
    sampled = F.grid_sample(
        x.reshape(b * dg, c // dg, h, w), grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )  # (B·G, C/G, K·Ho, Wo)
    sampled = sampled.reshape(b, dg, c // dg, k, ho, wo) * mask.reshape(b, dg, 1, k, ho, wo)
    cols = sampled.reshape(b, groups, c_per_group * k, ho * wo)  # channel-major, then kernel location
    wmat = weight.reshape(groups, o // groups, c_per_group * k)
    out = torch.einsum("gok,bgkp->bgop", wmat, cols).reshape(b, o, ho, wo)
    if bias is not None:
        out = out + bias.reshape(1, -1, 1, 1)
    return out


def modulated_deform_conv2d(
    x: Tensor, offset: Tensor, mask: Tensor, weight: Tensor, bias: Tensor | None, stride, padding, dilation
) -> Tensor:
    """DCNv2 sampling + convolution (shapes as :func:`deform_conv2d_torch`). torchvision's kernel when
    available, else the pure-PyTorch path. Under autocast the op runs in float32 (as torchvision's
    autocast rule does) and returns float32."""
    if torch.is_autocast_enabled(x.device.type) or x.dtype != weight.dtype:
        with torch.autocast(x.device.type, enabled=False):
            return modulated_deform_conv2d(
                x.float(), offset.float(), mask.float(), weight.float(),
                None if bias is None else bias.float(), stride, padding, dilation,
            )
    fn = _torchvision_deform_conv2d()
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
        return modulated_deform_conv2d(x, offset, mask, self.weight, self.bias, self.stride, self.padding,
                                       self.dilation)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
                f"padding={self.padding}, dilation={self.dilation}, groups={self.groups}, "
                f"deform_groups={self.deform_groups}, bias={self.bias is not None}")


__all__ = ["ModulatedDeformConv2d", "deform_conv2d_torch", "modulated_deform_conv2d"]
