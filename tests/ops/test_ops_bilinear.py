"""ops.bilinear_taps against F.grid_sample(bilinear, zeros, align_corners=False)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from hybridocc.ops.bilinear import bilinear_taps


def test_bilinear_taps_gather_equals_grid_sample_float64():
    """Points inside, on the border and well outside the map; the taps gathered from the (h·w, C) rows."""
    g = torch.Generator().manual_seed(0)
    h, w, c = 5, 7, 3
    maps = torch.randn(1, c, h, w, generator=g, dtype=torch.float64)
    grid = torch.rand(1, 1, 200, 2, generator=g, dtype=torch.float64) * 3 - 1.5  # a third outside [-1, 1]
    grid[0, 0, :4] = torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [-4.0, 0.3]], dtype=torch.float64)
    want = F.grid_sample(maps, grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0, :, 0].T
    px = ((grid[0, 0, :, 0] + 1) * w - 1) / 2
    py = ((grid[0, 0, :, 1] + 1) * h - 1) / 2
    index, weight = bilinear_taps(py, px, h, w)
    assert index.shape == weight.shape == (200, 4) and index.dtype == torch.int64
    assert int(index.min()) >= 0 and int(index.max()) < h * w
    rows = maps[0].permute(1, 2, 0).reshape(h * w, c)
    got = (rows[index] * weight[..., None]).sum(1)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    assert torch.equal(weight[3], torch.zeros(4, dtype=torch.float64))  # far outside: nothing read
