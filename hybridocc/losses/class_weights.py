"""Class-frequency CE weights for SemanticKITTI, as MonoScene / VoxFormer / OccFormer train with them.

The frequencies are MonoScene's published constants (voxel counts of the 20 SemanticKITTI SSC classes over
its training split, class 0 = empty first): astra-vision/MonoScene ``monoscene/data/semantic_kitti/params.py``
(``semantic_kitti_class_frequencies``; the same table is in SceneRF's ``scenerf/data/semantic_kitti/params.py``;
anchors §5.4). MonoScene's ``scripts/train_monoscene.py`` weights the CE by 1 / ln(f_c + 0.001).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

SEMANTIC_KITTI_CLASS_FREQUENCIES: tuple[float, ...] = (
    5.41773033e09, 1.57835390e07, 1.25136000e05, 1.18809000e05, 6.46799000e05,
    8.21951000e05, 2.62978000e05, 2.83696000e05, 2.04750000e05, 6.16887030e07,
    4.50296100e06, 4.48836500e07, 2.26992300e06, 5.68402180e07, 1.57196520e07,
    1.58442623e08, 2.06162300e06, 3.69705220e07, 1.15198800e06, 3.34146000e05,
)
"""Voxel counts of empty, car, bicycle, motorcycle, truck, other-vehicle, person, bicyclist, motorcyclist,
road, parking, sidewalk, other-ground, building, fence, vegetation, trunk, terrain, pole, traffic-sign."""

CLASS_FREQUENCIES: dict[str, tuple[float, ...]] = {"semantickitti": SEMANTIC_KITTI_CLASS_FREQUENCIES}
"""``loss.class_weights`` name -> its frequency table."""


def frequency_weights(frequencies, eps: float = 0.001) -> Tensor:
    """(C,) float32 CE weights 1 / ln(f_c + eps) (MonoScene). Every f_c must be > 1 (ln > 0)."""
    freqs = [float(f) for f in frequencies]
    if not freqs or min(freqs) + eps <= 1.0:
        raise ValueError(f"frequency_weights: class frequencies must be voxel counts > 1, got {freqs}")
    return torch.tensor([1.0 / math.log(f + eps) for f in freqs], dtype=torch.float32)


def class_weights(name: str, num_classes: int) -> Tensor | None:
    """``loss.class_weights`` -> (num_classes,) weights, or None for "none"."""
    if name == "none":
        return None
    if name not in CLASS_FREQUENCIES:
        raise ValueError(f"loss.class_weights: expected one of {('none', *CLASS_FREQUENCIES)}, got {name!r}")
    freqs = CLASS_FREQUENCIES[name]
    if len(freqs) != num_classes:
        raise ValueError(f"loss.class_weights={name} has {len(freqs)} classes but data.num_classes is {num_classes}")
    return frequency_weights(freqs)
