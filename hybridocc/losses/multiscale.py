"""Multi-scale supervision: the level loss weights; the coarse labels (``multiscale_labels``, ``label_pyramid``)
live in :mod:`hybridocc.geometry.labels` and are re-exported here."""

from __future__ import annotations

from hybridocc.geometry.labels import label_pyramid, multiscale_labels

__all__ = ["label_pyramid", "level_weights", "multiscale_labels"]


def level_weights(num_levels: int = 4, decay: float = 0.5) -> list[float]:
    """Loss weight of each level, coarse to fine: α_l = decay^(L - l), l = 1..L. Default [0.125, 0.25, 0.5, 1.0]."""
    if int(num_levels) < 1:
        raise ValueError(f"level_weights: num_levels must be >= 1, got {num_levels}")
    n = int(num_levels)
    return [float(decay) ** (n - l) for l in range(1, n + 1)]
