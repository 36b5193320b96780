"""The SurroundOcc baseline (anchors.md §1.5-1.10) assembled from hybridocc's parts.

Three dense attention levels (coarse -> fine, e.g. 25x25x2 / 50x50x4 / 100x100x8), each attending ONE FPN
level, SurroundOcc's per-layer dense 3D convs, then the 3D-deconv decoder to the finest grid with a skip
from each encoder volume, and four 1x1x1 heads (no bias). Output: 4 dense logit volumes, coarse -> fine.
"""

from __future__ import annotations

from torch import Tensor, nn

from hybridocc.geometry import CameraViews, VoxelGrid
from hybridocc.model.transformer.layers import group_norm_groups
from hybridocc.model.transformer.level import TransformerLevel
from hybridocc.model.transformer.queries import QuerySet


def _block(cin: int, cout: int, up: bool) -> nn.Sequential:
    conv = nn.ConvTranspose3d(cin, cout, 2, stride=2, bias=False) if up else nn.Conv3d(cin, cout, 3, padding=1, bias=False)
    return nn.Sequential(conv, nn.GroupNorm(group_norm_groups(cout), cout), nn.ReLU(inplace=True))


class SurroundOccVolume(nn.Module):
    """grids: the 4 grids coarse -> fine; encoder levels use grids[0..2] with FPN maps X1..X3."""

    def __init__(self, grids: list[VoxelGrid], in_channels: int, embed_dims=(512, 256, 128), num_layers=(6, 3, 1),
                 num_points=(8, 4, 2), decoder_dims=(256, 128, 64, 32), num_heads: int = 8, ffn_ratio: int = 2,
                 dropout: float = 0.1, num_classes: int = 17, num_cams: int = 6, chunk_size: int = 32768):
        super().__init__()
        if len(grids) != 4:
            raise ValueError("SurroundOccVolume needs 4 grids (3 attention levels + the finest)")
        self.grids = grids
        e0, e1, e2 = embed_dims
        d0, d1, d2, d3 = decoder_dims
        self.encoders = nn.ModuleList(
            TransformerLevel(grids[i], in_channels, embed_dims[i], None, num_layers[i], num_heads, num_points[i],
                             ffn_ratio, dropout, 0, num_cams, chunk_size=chunk_size)
            for i in range(3)
        )
        self.decoder = nn.ModuleList([
            _block(e0, d0, False), _block(d0, e1, True), _block(e1, d1, False), _block(d1, e2, True),
            _block(e2, d2, False), _block(d2, d2, True), _block(d2, d3, False),
        ])
        self.heads = nn.ModuleList(nn.Conv3d(c, num_classes, 1, bias=False) for c in (d0, d1, d2, d3))

    def forward(self, feats: list[Tensor], views: CameraViews) -> list[Tensor]:
        """feats: FPN maps coarse -> fine, each (B, N, C, h, w) -> 4 logit volumes (B, classes, X, Y, Z)."""
        b = feats[0].shape[0]
        volumes = []
        for i, enc in enumerate(self.encoders):
            qs = QuerySet.dense(self.grids[i], b, feats[i].device)
            q, _ = enc(feats[i], qs, views)
            x, y, z = self.grids[i].shape
            volumes.append(q.view(b, x, y, z, -1).permute(0, 4, 1, 2, 3))  # (B·X·Y·Z, D) -> (B, X, Y, Z, D) -> (B, D, X, Y, Z)
        outs = []
        h = self.decoder[0](volumes[0])
        outs.append(self.heads[0](h))
        h = self.decoder[1](h) + volumes[1]
        h = self.decoder[2](h)
        outs.append(self.heads[1](h))
        h = self.decoder[3](h) + volumes[2]
        h = self.decoder[4](h)
        outs.append(self.heads[2](h))
        h = self.decoder[6](self.decoder[5](h))
        outs.append(self.heads[3](h))
        return outs
