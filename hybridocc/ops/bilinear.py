"""The 4 bilinear taps of sample points in a 2D map, as rows of the map for a gather.

Used where a bilinear read runs as one ``F.embedding_bag`` (mode sum, the tap weights as per-sample weights)
over the channels-last rows of the map: the DCNv2 sampling (``model/backbone/dcn.py``) and the sphere maps'
resampling (``model/nerf/spherical.py``); and by the sphere maps' point lookup (``SphericalFeatures.lookup_flat``,
one weighted gather per corner). The reference is ``F.grid_sample(bilinear, zeros)``, which the tests
of its users compare against.
"""

from __future__ import annotations

import torch
from torch import Tensor


def bilinear_taps(py: Tensor, px: Tensor, h: int, w: int) -> tuple[Tensor, Tensor]:
    """py, px (...) pixel coordinates (pixel centres at integers) in an (h, w) map -> (index, weight), both
    (..., 4), corners in the order (y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1) with y0 = floor(py):
    index the row y·w + x of each corner (clamped into the map), int64; weight its bilinear weight in py's
    dtype, 0 for a corner outside the map (it then reads a clamped row that contributes nothing)."""
    y0, x0 = torch.floor(py), torch.floor(px)
    ly, lx = py - y0, px - x0
    y0, x0 = y0.long(), x0.long()
    ys = torch.stack((y0, y0, y0 + 1, y0 + 1), dim=-1)
    xs = torch.stack((x0, x0 + 1, x0, x0 + 1), dim=-1)
    wy = torch.stack((1 - ly, 1 - ly, ly, ly), dim=-1)
    wx = torch.stack((1 - lx, lx, 1 - lx, lx), dim=-1)
    inside = (ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)
    return ys.clamp(0, h - 1) * w + xs.clamp(0, w - 1), wy * wx * inside


__all__ = ["bilinear_taps"]
