"""The depth cue: a per-pixel depth distribution on the finest FPN map, and what it says of each query's voxel.

A voxel query attends to the pixels its centre projects to, but every voxel on a camera ray projects to the
same pixel: image features alone do not say whether the voxel lies in front of the surface seen there, on it
or behind it. A depth distribution per pixel does (LSS / BEVDepth: D uniform bins over [0, far), a softmax per
pixel, supervised by the nearest LiDAR point of each cell). For a voxel of half-size h whose centre lies at
camera depth z and projects to pixel p, with F_p the distribution's CDF:

    front  = F_p(z - h)                  the surface seen at p lies in front of the voxel (it is hidden)
    inside = F_p(z + h) - F_p(z - h)     the surface lies inside the voxel

each averaged over the cameras that see the voxel centre, plus ``seen`` (1 when a camera sees it, else 0, and
then front = inside = 0). The levels embed the three values (M, 3) into their initial queries
(``model.transformer.depth_cue``); the CE on the bins is a term of the criterion (``loss.depth_cue_weight``).
The CDF inside a bin is linear (the bin's mass spread uniformly over it).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hybridocc.geometry import CameraViews, project_points
from hybridocc.ops import scatter_mean

IGNORE_BIN = -1
"""Target of a cell without a LiDAR point inside [0, far)."""


class DepthDistributionHead(nn.Module):
    """in_channels -> num_bins depth logits per pixel: conv3x3 -> ReLU -> conv1x1 (per camera map).

    feats (B, N, C, h, w) -> logits (B, N, D, h, w) over D uniform bins of [0, far)."""

    def __init__(self, in_channels: int, num_bins: int, far: float):
        super().__init__()
        if int(num_bins) < 2:
            raise ValueError(f"DepthDistributionHead: num_bins must be >= 2, got {num_bins}")
        if not float(far) > 0.0:
            raise ValueError(f"DepthDistributionHead: far must be > 0 (metres), got {far}")
        self.num_bins, self.far = int(num_bins), float(far)
        self.net = nn.Sequential(nn.Conv2d(in_channels, in_channels, 3, padding=1), nn.ReLU(inplace=True),
                                 nn.Conv2d(in_channels, self.num_bins, 1))

    def forward(self, feats: Tensor) -> Tensor:
        b, n = feats.shape[:2]
        # (B·N, C, h, w) -> (B·N, D, h, w) -> (B, N, D, h, w)
        return self.net(feats.flatten(0, 1)).unflatten(0, (b, n))


def nearest_cell_depth(depth: Tensor, hw: tuple[int, int], far: float) -> Tensor:
    """depth (B, N, H, W) sparse LiDAR z-depth at input pixels (0 = no point) -> (B, N, h, w) the depth of the
    nearest point in (0, far) in each (H / h) x (W / w) cell (BEVDepth's target), 0 where the cell has none.

    H and W must be multiples of h and w (the encoder's maps cover the padded input exactly)."""
    if depth.dim() != 4:
        raise ValueError(f"depth cue targets: depth must be (B, N, H, W), got {tuple(depth.shape)}")
    b, n, hh, ww = depth.shape
    h, w = int(hw[0]), int(hw[1])
    if h < 1 or w < 1 or hh % h or ww % w:
        raise ValueError(f"depth cue targets: the map {h}x{w} must divide the depth image {hh}x{ww}")
    sy, sx = hh // h, ww // w
    valid = (depth > 0) & (depth < far)
    d = torch.where(valid, depth, torch.full_like(depth, float("inf")))
    nearest = d.reshape(b, n, h, sy, w, sx).amin(dim=(3, 5))  # (B, N, h, sy, w, sx) -> (B, N, h, w)
    return torch.where(torch.isfinite(nearest), nearest, torch.zeros_like(nearest))


def depth_bin_targets(depth: Tensor, hw: tuple[int, int], num_bins: int, far: float) -> Tensor:
    """depth (B, N, H, W) sparse LiDAR z-depth at input pixels (0 = no point) -> (B, N, h, w) int64 bin of
    :func:`nearest_cell_depth`, ``IGNORE_BIN`` where the cell has no point in (0, far)."""
    nearest = nearest_cell_depth(depth, hw, far)
    bins = (nearest * (num_bins / far)).floor().clamp(0, num_bins - 1)
    return torch.where(nearest > 0, bins, torch.full_like(bins, IGNORE_BIN)).long()


def expected_depth(logits: Tensor, far: float) -> Tensor:
    """logits (B, N, D, h, w) over D uniform bins of [0, far) -> (B, N, h, w) the distribution's mean depth
    (bin centres)."""
    d = logits.shape[2]
    centres = (torch.arange(d, device=logits.device, dtype=torch.float32) + 0.5) * (far / d)
    return (logits.float().softmax(dim=2) * centres.view(1, 1, d, 1, 1)).sum(dim=2)


def depth_ce_per_sample(logits: Tensor, targets: Tensor) -> Tensor:
    """logits (B, N, D, h, w), targets (B, N, h, w) int64 (``IGNORE_BIN`` ignored) -> (B,) mean CE over each
    sample's supervised cells (0 for a sample without any: an exact 0 that keeps the logits' graph)."""
    b, d = logits.shape[0], logits.shape[2]
    per_cell = F.cross_entropy(logits.movedim(2, -1).reshape(-1, d).float(), targets.reshape(-1).clamp_min(0),
                               reduction="none").reshape(b, -1)  # (B·N·h·w,) -> (B, N·h·w)
    mask = (targets.reshape(b, -1) != IGNORE_BIN).to(per_cell.dtype)
    return (per_cell * mask).sum(dim=1) / mask.sum(dim=1).clamp_min(1.0)


def voxel_depth_evidence(probability: Tensor, centers: Tensor, query_batch: Tensor, views: CameraViews,
                         half_size: float, far: float) -> Tensor:
    """What the depth distributions say of each query's voxel (module docstring).

    probability (B, N, D, h, w): the softmax of :class:`DepthDistributionHead`'s logits over D uniform bins of
    [0, far); centers (M, 3) grid-frame metres; query_batch (M,) long; half_size: the voxel's half edge (m)
    -> (M, 3) float: (front, inside, seen). The pixel is the map cell the centre projects into.
    """
    m = centers.shape[0]
    b, n, d, h, w = probability.shape
    out = probability.new_zeros(m, 3)
    if m == 0:
        return out + 0.0 * probability.sum()  # keeps the graph: every parameter gets a (zero) gradient
    uv, z, visible = project_points(centers.unsqueeze(1), views.grid2img[query_batch], views.image_hw)
    uv, z, visible = uv[:, :, 0], z[:, :, 0], visible[:, :, 0]  # (M, N, 1, ·) -> (M, N, ·)
    q_idx, cam = visible.nonzero(as_tuple=True)  # the visible (query, camera) pairs (P,)
    p = _cell_distribution(probability, query_batch[q_idx] * n + cam, uv[q_idx, cam])  # (P, D)
    depth = z[q_idx, cam].to(p.dtype)
    front = bin_cdf(p, depth - half_size, far)
    inside = bin_cdf(p, depth + half_size, far) - front
    pairs = torch.stack([front, inside, torch.ones_like(front)], dim=1)  # (P, 3)
    return scatter_mean(pairs, q_idx, m) * visible.any(dim=1, keepdim=True).to(p.dtype)  # (M, 3); unseen: 0


def _cell_distribution(probability: Tensor, camera: Tensor, uv: Tensor) -> Tensor:
    """probability (B, N, D, h, w), camera (P,) long flat b * N + n, uv (P, 2) normalised (u / W, v / H) inside
    the image -> (P, D): the distribution of the map cell each uv falls in."""
    d, h, w = probability.shape[2:]
    col = (uv[:, 0] * w).long().clamp(0, w - 1)
    row = (uv[:, 1] * h).long().clamp(0, h - 1)
    cell = (camera * h + row) * w + col  # index into (B·N, h, w)
    return probability.movedim(2, -1).reshape(-1, d)[cell]  # (B, N, h, w, D) -> (B·N·h·w, D) -> (P, D)


def bin_cdf(p: Tensor, t: Tensor, far: float) -> Tensor:
    """p (P, D) probabilities of D uniform bins of [0, far), t (P,) metres -> (P,) P(depth < t), linear inside
    each bin; 0 for t <= 0 and 1 for t >= far."""
    d = p.shape[1]
    k = (t * (d / far)).clamp(0.0, float(d))  # position in bins
    i = k.floor().long().clamp_max(d - 1)
    frac = (k - i.to(k.dtype)).clamp(0.0, 1.0)
    before = torch.cumsum(p, dim=1) - p  # (P, D) mass of the bins below each bin
    rows = torch.arange(p.shape[0], device=p.device)
    return before[rows, i] + frac * p[rows, i]


def point_depth_evidence(probability: Tensor, camera: Tensor, points: Tensor, cam2img: Tensor,
                         image_hw: tuple[int, int], far: float) -> Tensor:
    """What the depth distribution of one camera says of points in that camera's frame (the NeRF field's
    depth prior, ``model.nerf.depth_prior``).

    probability (B, N, D, h, w): the softmax over D uniform bins of [0, far); camera (P,) long flat index
    b * N + n; points (P, 3) in that camera's frame (OpenCV, z forward); cam2img (B, N, 4, 4); image_hw (H, W)
    of the input -> (P, 3) float: (F_p(z), p_k(z), seen), with p the map cell the point projects into, F_p its
    CDF at the point's depth z (the surface seen there lies in front of the point) and p_k(z) the probability of
    the bin holding z (the surface lies at the point's depth); all 0 where the point projects outside the image
    or lies behind the camera (seen = 0)."""
    b, n, d = probability.shape[:3]
    if points.dim() != 2 or points.shape[1] != 3 or camera.shape != points.shape[:1]:
        raise ValueError(f"point_depth_evidence: need camera (P,) and points (P, 3), got {tuple(camera.shape)} and "
                         f"{tuple(points.shape)}")
    out = probability.new_zeros(points.shape[0], 3)
    if points.shape[0] == 0:
        return out
    # each point into its own camera: (P, 1, 3) x (P, 1, 4, 4) -> uv (P, 1, 1, 2), z and seen (P, 1, 1)
    uv, z, seen = project_points(points.unsqueeze(1), cam2img.reshape(b * n, 1, 4, 4)[camera], image_hw)
    idx = seen[:, 0, 0].nonzero(as_tuple=True)[0]
    p = _cell_distribution(probability, camera[idx], uv[idx, 0, 0])  # (S, D)
    depth = z[idx, 0, 0].to(p.dtype)
    k_bin = (depth * (d / far)).floor().long().clamp(0, d - 1)
    at = torch.where(depth < far, p[torch.arange(p.shape[0], device=p.device), k_bin], torch.zeros_like(depth))
    out[idx] = torch.stack([bin_cdf(p, depth, far), at, torch.ones_like(depth)], dim=1)
    return out


@dataclass
class CameraDepth:
    """The depth cue's distributions with the cameras they were predicted in: what the NeRF field's depth prior
    reads at camera-frame points (``model.nerf.depth_prior``).

    probability (B, N, D, h, w) the softmax over D uniform bins of [0, far), detached (the field reads the
    distribution; only the cue's CE trains it); cam2img (B, N, 4, 4); image_hw (H, W) of the input."""

    probability: Tensor
    cam2img: Tensor
    image_hw: tuple[int, int]
    far: float

    @classmethod
    def of(cls, logits: Tensor, far: float, views: CameraViews) -> "CameraDepth":
        """logits (B, N, D, h, w) of :class:`DepthDistributionHead` and the batch's cameras -> CameraDepth."""
        if logits.dim() != 5 or tuple(logits.shape[:2]) != tuple(views.cam2img.shape[:2]):
            raise ValueError(f"CameraDepth: logits must be (B, N, D, h, w) with (B, N) = "
                             f"{tuple(views.cam2img.shape[:2])} like the views, got {tuple(logits.shape)}")
        return cls(logits.detach().float().softmax(dim=2), views.cam2img, views.image_hw, float(far))

    def at(self, camera: Tensor, points: Tensor) -> Tensor:
        """camera (P,) flat b * N + n, points (P, 3) in that camera's frame -> (P, 3) :func:`point_depth_evidence`."""
        return point_depth_evidence(self.probability, camera, points, self.cam2img, self.image_hw, self.far)
