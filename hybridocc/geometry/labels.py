"""Labels of the voxel pyramid: coarse ground truth by voxel-block majority, every level of a batch.

Shared by the batches (``hybridocc.data.batch.collate`` builds the pyramid) and the losses
(``hybridocc.losses`` re-exports both functions).
"""

from __future__ import annotations

import torch
from torch import Tensor


def multiscale_labels(voxels: Tensor, factor: int, num_classes: int | None = None,
                      ignore_index: int = 255) -> Tensor:
    """Coarse labels of f×f×f blocks. voxels (B, X, Y, Z) int -> (B, X/f, Y/f, Z/f) int64.

    Fine voxel (x, y, z) belongs to coarse voxel (x // f, y // f, z // f) (DESIGN.md §3). Per block:
      - any child semantic (1..C-1): the most frequent semantic class among the children; ties go to the
        smallest class id; empty and ignored children do not vote;
      - else any child empty (0): 0 (a block of only empty and unknown space is supervised as empty);
      - else (all children ignore): ``ignore_index``.
    This differs from SurroundOcc's scatter ("last write wins", anchors §1.10) by being deterministic.
    num_classes: C (labels must lie in [0, C) or equal ignore_index); inferred as max label + 1 if None.
    factor 1 returns a copy. The label range is read back in one host read (min and max together, no
    boolean-mask copy): this runs where the batch is made (``data.batch.collate``, on the loader's CPU
    tensors), the boundary where labels are checked, not in the model's hot path.
    """
    if voxels.dim() != 4:
        raise ValueError(f"multiscale_labels: voxels must be (B, X, Y, Z), got shape {tuple(voxels.shape)}")
    if voxels.is_floating_point():
        raise ValueError(f"multiscale_labels: voxels must be integer labels, got dtype {voxels.dtype}")
    f = int(factor)
    b, x, y, z = voxels.shape
    if f < 1 or x % f or y % f or z % f:
        raise ValueError(f"multiscale_labels: factor {factor} must be >= 1 and divide the grid {(x, y, z)}")
    v = voxels.long()
    lo, hi = _label_range(v, ignore_index)
    if lo < 0:
        raise ValueError(f"multiscale_labels: negative label {lo} in voxels")
    top = hi + 1 if hi >= 0 else 1
    c = max(int(num_classes) if num_classes is not None else top, 2)
    if top > c:
        raise ValueError(f"multiscale_labels: label {top - 1} >= num_classes {c} (and not ignore {ignore_index})")
    if f == 1:
        return v.clone()
    # (B, X', f, Y', f, Z', f) -> (N, f³) children per coarse voxel; ignore becomes bin C
    blocks = v.reshape(b, x // f, f, y // f, f, z // f, f).permute(0, 1, 3, 5, 2, 4, 6).reshape(-1, f ** 3)
    codes = torch.where(blocks == ignore_index, torch.full_like(blocks, c), blocks)
    counts = torch.zeros(codes.shape[0], c + 1, dtype=torch.int32, device=v.device)
    counts.scatter_add_(1, codes, torch.ones_like(codes, dtype=torch.int32))
    semantic = counts[:, 1:c]
    majority = semantic.argmax(dim=1) + 1          # argmax returns the first maximum: smallest id on ties
    fallback = torch.where(counts[:, 0] > 0, torch.zeros_like(majority), torch.full_like(majority, ignore_index))
    out = torch.where(semantic.sum(dim=1) > 0, majority, fallback)
    return out.reshape(b, x // f, y // f, z // f)  # (B·X'·Y'·Z',) -> (B, X', Y', Z')


def _label_range(v: Tensor, ignore_index: int) -> tuple[int, int]:
    """(min, max) over the labels != ignore_index of v (int64) in one host read; (0, -1) if there are none."""
    if v.numel() == 0:
        return 0, -1
    ignored = v == ignore_index
    big = torch.iinfo(torch.int64).max
    lo, hi = torch.stack([torch.where(ignored, torch.full_like(v, big), v).amin(),
                          torch.where(ignored, torch.full_like(v, -1), v).amax()]).tolist()
    return (0, -1) if lo == big else (lo, hi)


def label_pyramid(voxels: Tensor, num_levels: int = 4) -> list[Tensor]:
    """The labels of every level, coarse -> fine: [multiscale_labels(voxels, 2^(L-1-l)) for l < L].

    voxels (B, X, Y, Z) int on the finest grid -> L tensors (B, X / 2^(L-1-l), ...) int64; the last one
    is ``voxels`` itself (as int64). Computed once per batch (``hybridocc.data.batch.collate``); the model
    (branch BCE targets) and the criterion (CE targets) read it.
    """
    if int(num_levels) < 1:
        raise ValueError(f"label_pyramid: num_levels must be >= 1, got {num_levels}")
    n = int(num_levels)
    return [multiscale_labels(voxels, 2 ** (n - 1 - l)) if l < n - 1 else voxels.long() for l in range(n)]
