"""Positional encoding of 3D points (pixelNeRF / SceneRF, anchors §3.4)."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class PositionalEncoding(nn.Module):
    """gamma(x) = [x, sin(pi 2^0 x), cos(pi 2^0 x), ..., sin(pi 2^(L-1) x), cos(pi 2^(L-1) x)].

    x (..., D) -> (..., D * (include_input + 2 L)); with D = 3 and L = 6 that is 39 dims (SceneRF).
    The input is divided by ``scale`` first. SceneRF (anchors §3.4) encodes raw camera-frame metres
    (scale 1): periods 2 m down to 6.25 cm, finer than a voxel, with the raw metres prepended; the branch
    does the same by default (``model.nerf.pe_space=metric``). ``pe_space=far`` passes the far plane as
    ``scale`` instead (coordinates of order 1; shortest period 2 far / 32, ~3.75 m for far = 60).
    Layout: the raw input first, then per frequency the D sines followed by the D cosines.
    """

    def __init__(self, num_freqs: int = 6, include_input: bool = True, scale: float = 1.0, in_dim: int = 3) -> None:
        super().__init__()
        if num_freqs < 0 or scale <= 0 or in_dim < 1:
            raise ValueError(
                f"PositionalEncoding: need num_freqs >= 0, scale > 0, in_dim >= 1, got {num_freqs}, {scale}, {in_dim}"
            )
        if num_freqs == 0 and not include_input:
            raise ValueError("PositionalEncoding: empty encoding (no frequencies and no raw input)")
        self.num_freqs = int(num_freqs)
        self.include_input = bool(include_input)
        self.scale = float(scale)
        self.in_dim = int(in_dim)
        self.register_buffer("freqs", math.pi * 2.0 ** torch.arange(num_freqs, dtype=torch.float32), persistent=False)

    @property
    def out_dim(self) -> int:
        return self.in_dim * (int(self.include_input) + 2 * self.num_freqs)

    def forward(self, x: Tensor) -> Tensor:
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"PositionalEncoding: expected last dim {self.in_dim}, got {tuple(x.shape)}")
        x = x / self.scale
        parts = [x] if self.include_input else []
        if self.num_freqs:
            ang = x.unsqueeze(-2) * self.freqs.to(x.dtype).unsqueeze(-1)  # (..., L, D)
            parts.append(torch.cat([ang.sin(), ang.cos()], dim=-1).flatten(-2))  # (..., L * 2D)
        return torch.cat(parts, dim=-1)

    def extra_repr(self) -> str:
        return f"num_freqs={self.num_freqs}, include_input={self.include_input}, scale={self.scale}"
