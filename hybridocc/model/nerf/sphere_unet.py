"""A small U-Net over a level's spherical feature maps (SceneRF's sphere decoder, anchors §3.3).

SceneRF decodes its image features in sphere space, so that the cells of the ±margin beyond the image
(where no pixel projects) get features hallucinated from their neighbourhood instead of zeros. Here the
maps already are on the sphere (``SphericalFeatures``: C resampled feature channels, zero outside the
image, + a validity channel); the U-Net reads all C + 1 channels and adds its output to the C feature
channels:

    maps (B·N, C + 1, Hs, Ws) -> enc (C+1 -> w) -> down (stride 2, w -> 2w) -> down (stride 2, 2w -> 2w)
    -> dilated residual blocks (1, 2, 3: the receptive field reaches across the margin) -> up + skip
    -> up + skip -> 1x1 (w -> C), zero-initialised;  features' = features + output, validity unchanged.

``stride`` 2 makes the first conv stride 2 as well: the whole U-Net runs on (Hs/2, Ws/2) and its output is
upsampled bilinearly to (Hs, Ws) before the sum (full-resolution detail comes from the maps themselves, the
U-Net only adds a smooth correction and its receptive field doubles in pixels). About 1/4 of the
multiply-adds of stride 1: at nuScenes scale (the real keyframe's 6 maps of 166x324 at V4, width 64, 2 CPU
threads, median of 3, in turn) 3.64 s -> 1.16 s fp32, 2.17 s -> 0.78 s under bf16 autocast.

The zero-initialised output makes a fresh U-Net the identity (the plain sphere maps), so switching it on
starts from the branch without it.

Layout: the U-Net runs channels-last (its 4-d weights are stored so, and the maps are taken so; at nuScenes
scale on CPU 0.83x the time of NCHW in fp32, 0.80x under bf16 autocast) and returns channels-last maps.
``forward(maps, inplace=True)`` adds its output into ``maps`` instead of into a copy, one map at a time
(inference: at the branch's memory peak one map volume less, and the U-Net's temporaries are one map's;
refused where autograd would need the input). Widths are ours (SceneRF's decoder, on EfficientNet-B7 taps, is far
wider); norms are GroupNorm (batches of B·N sphere maps are small), activations LeakyReLU as SceneRF's.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def _norm(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(8 if c % 8 == 0 else 1, c)


class _Res(nn.Module):
    """x + conv(lrelu(norm(conv(x)))) with dilation d, then LeakyReLU (SceneRF's BasicBlock, GroupNorm)."""

    def __init__(self, c: int, dilation: int) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(c, c, 3, padding=dilation, dilation=dilation), _norm(c), nn.LeakyReLU(),
                                  nn.Conv2d(c, c, 3, padding=dilation, dilation=dilation), _norm(c))

    def forward(self, x: Tensor) -> Tensor:
        return F.leaky_relu(x + self.body(x))


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1), _norm(cout), nn.LeakyReLU())


class SphereUNet(nn.Module):
    """channels C of the features (the maps hold C + 1 with validity); width w of the first stage; stride
    1 (full resolution) or 2 (the U-Net on half-resolution maps, output upsampled)."""

    def __init__(self, channels: int, width: int | None = None, stride: int = 1) -> None:
        super().__init__()
        if channels < 1:
            raise ValueError(f"SphereUNet: channels must be >= 1, got {channels}")
        if stride not in (1, 2):
            raise ValueError(f"SphereUNet: stride must be 1 or 2, got {stride}")
        w = int(width or max(8, channels))
        self.channels, self.stride = int(channels), int(stride)
        self.enc = nn.Sequential(_conv(channels + 1, w, stride=stride), _Res(w, 1))
        self.down1 = nn.Sequential(_conv(w, 2 * w, stride=2), _Res(2 * w, 1))
        self.down2 = nn.Sequential(_conv(2 * w, 2 * w, stride=2), _Res(2 * w, 1), _Res(2 * w, 2), _Res(2 * w, 3))
        self.up1 = nn.Sequential(_conv(4 * w, 2 * w), _Res(2 * w, 1))
        self.up0 = nn.Sequential(_conv(3 * w, w), _Res(w, 1))
        self.out = nn.Conv2d(w, channels, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.to(memory_format=torch.channels_last)  # the conv weights; state_dict loads keep their layout

    def forward(self, maps: Tensor, inplace: bool = False) -> Tensor:
        """maps (M, C + 1, Hs, Ws), last channel validity -> (M, C + 1, Hs, Ws) channels-last: features +
        U-Net, same validity. inplace: the sum is written into ``maps`` (which must then be channels-last,
        and not need gradients) and ``maps`` is returned."""
        if maps.ndim != 4 or maps.shape[1] != self.channels + 1:
            raise ValueError(f"SphereUNet: maps must be (M, {self.channels + 1}, Hs, Ws), got {tuple(maps.shape)}")
        if inplace:
            if torch.is_grad_enabled() and (maps.requires_grad or any(p.requires_grad for p in self.parameters())):
                raise ValueError("SphereUNet: inplace=True only without autograd (torch.no_grad()): the "
                                 "convolutions keep their input for the backward pass")
            if not maps.is_contiguous(memory_format=torch.channels_last):
                raise ValueError("SphereUNet: inplace=True needs channels-last maps (SphericalFeatures.build's layout)")
            for i in range(maps.shape[0]):  # one map at a time (GroupNorm is per map): one map's temporaries
                maps[i:i + 1, :-1] += self._residual(maps[i:i + 1])
            return maps
        maps = maps.contiguous(memory_format=torch.channels_last)  # no copy when it already is
        out = maps.clone()  # clone keeps the channels-last layout
        out[:, :-1] += self._residual(maps)
        return out

    def _residual(self, maps: Tensor) -> Tensor:
        """maps (M, C + 1, Hs, Ws) -> the U-Net's output (M, C, Hs, Ws), added to the feature channels;
        under autocast in its dtype (the sum is in the maps' dtype)."""
        e0 = self.enc(maps)  # (M, w, Hs/s, Ws/s), s = stride
        e1 = self.down1(e0)  # (M, 2w, Hs/2s, Ws/2s)
        e2 = self.down2(e1)  # (M, 2w, Hs/4s, Ws/4s)
        u1 = F.interpolate(e2, size=e1.shape[-2:], mode="bilinear", align_corners=False)
        u1 = self.up1(torch.cat([u1, e1], dim=1))  # (M, 4w -> 2w, Hs/2s, Ws/2s)
        u0 = F.interpolate(u1, size=e0.shape[-2:], mode="bilinear", align_corners=False)
        u0 = self.up0(torch.cat([u0, e0], dim=1))  # (M, 3w -> w, Hs/s, Ws/s)
        out = self.out(u0)  # (M, C, Hs/s, Ws/s)
        if out.shape[-2:] != maps.shape[-2:]:  # stride 2: back to the maps' size
            out = F.interpolate(out, size=maps.shape[-2:], mode="bilinear", align_corners=False)
        return out  # (M, C, Hs, Ws)
