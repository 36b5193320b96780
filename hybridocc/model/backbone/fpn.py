"""Feature Pyramid Network (Lin et al. 2017) in the mmdet ``FPN`` form used by SurroundOcc/HybridOcc.

Lateral 1x1 convs, top-down nearest upsampling to the exact size of the finer map (odd sizes are fine),
3x3 output convs; extra coarser levels (``num_outs > len(inputs)``) are stride-2 3x3 convs applied to
the previous output (mmdet ``add_extra_convs='on_output'``). mmdet's ``relu_before_extra_convs`` puts a
ReLU in front of every extra conv EXCEPT the first (whose input is the last regular output); that exact
behaviour is reproduced, so with 3 inputs and ``num_outs=4`` no ReLU is applied.

Inputs arrive fine -> coarse (backbone order); outputs leave COARSEST FIRST (X1 coarsest ... X_L finest,
the HybridOcc paper's indexing); ``out_strides`` is in the output order.

Parameter names (for checkpoint mapping): ``lateral_convs.i`` (input i, fine -> coarse),
``output_convs.i`` (= mmdet ``fpn_convs.i``), ``extra_convs.k`` (= mmdet ``fpn_convs.{len(inputs)+k}``).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn


class FPN(nn.Module):
    """in_channels / in_strides: per input, fine -> coarse (e.g. [512, 1024, 2048] / [8, 16, 32]).

    forward(feats: list of (B, in_channels[i], H_i, W_i), fine -> coarse)
        -> list of ``num_outs`` maps (B, out_channels, H_l, W_l), coarse -> fine.
    An extra level has size ceil(H/2) x ceil(W/2) of the level below it (3x3, stride 2, padding 1).
    """

    def __init__(
        self,
        in_channels: list[int],
        in_strides: list[int],
        out_channels: int = 256,
        num_outs: int = 4,
        relu_before_extra_convs: bool = True,
    ) -> None:
        super().__init__()
        in_channels = [int(c) for c in in_channels]
        in_strides = [int(s) for s in in_strides]
        if not in_channels or len(in_channels) != len(in_strides):
            raise ValueError(
                f"FPN needs one stride per input channel count, got in_channels={in_channels}, in_strides={in_strides}"
            )
        if any(c < 1 for c in in_channels) or int(out_channels) < 1:
            raise ValueError(f"FPN channels must be positive, got in={in_channels}, out={out_channels}")
        if any(b <= a for a, b in zip(in_strides, in_strides[1:])):
            raise ValueError(f"FPN in_strides must increase (inputs fine -> coarse), got {in_strides}")
        if int(num_outs) < len(in_channels):
            raise ValueError(f"FPN num_outs={num_outs} is smaller than the number of inputs ({len(in_channels)})")
        self.in_channels = in_channels
        self.in_strides = in_strides
        self.out_channels = int(out_channels)
        self.num_outs = int(num_outs)
        self.relu_before_extra_convs = bool(relu_before_extra_convs)
        c = self.out_channels
        self.lateral_convs = nn.ModuleList(nn.Conv2d(ci, c, kernel_size=1) for ci in in_channels)
        self.output_convs = nn.ModuleList(nn.Conv2d(c, c, kernel_size=3, padding=1) for _ in in_channels)
        n_extra = self.num_outs - len(in_channels)
        self.extra_convs = nn.ModuleList(nn.Conv2d(c, c, kernel_size=3, stride=2, padding=1) for _ in range(n_extra))
        fine_to_coarse = in_strides + [in_strides[-1] * 2 ** (k + 1) for k in range(n_extra)]
        self.out_strides: list[int] = fine_to_coarse[::-1]
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Xavier-uniform weights, zero biases (mmdet FPN init)."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def _check_inputs(self, feats: list[Tensor]) -> None:
        if len(feats) != len(self.in_channels):
            raise ValueError(f"FPN expects {len(self.in_channels)} feature maps (fine -> coarse), got {len(feats)}")
        for i, (f, c) in enumerate(zip(feats, self.in_channels)):
            if f.dim() != 4 or f.shape[1] != c:
                raise ValueError(f"FPN input {i} must be (B, {c}, H, W), got shape {tuple(f.shape)}")

    def forward(self, feats: list[Tensor]) -> list[Tensor]:
        self._check_inputs(feats)
        laterals = [conv(f) for conv, f in zip(self.lateral_convs, feats)]
        for i in range(len(laterals) - 1, 0, -1):
            up = F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:], mode="nearest")
            laterals[i - 1] = laterals[i - 1] + up
        outs = [conv(lat) for conv, lat in zip(self.output_convs, laterals)]
        del laterals
        for k, conv in enumerate(self.extra_convs):
            src = outs[-1]
            if k > 0 and self.relu_before_extra_convs:
                src = F.relu(src)
            outs.append(conv(src))
        return outs[::-1]


__all__ = ["FPN"]
