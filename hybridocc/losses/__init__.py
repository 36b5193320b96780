"""Losses: semantic CE (+ MonoScene/SurroundOcc scal losses), occupancy BCE, SILog depth, multi-scale targets.

All are plain functions; shapes are in each docstring. Semantic losses accept dense (B, C, X, Y, Z) or
sparse (M, C) logits.
"""

from hybridocc.losses.depth import silog_loss
from hybridocc.losses.multiscale import level_weights, multiscale_labels
from hybridocc.losses.occupancy import binary_occupancy, density_bce_loss, occupancy_bce_loss
from hybridocc.losses.semantic import ce_loss, geo_scal_loss, sem_scal_loss

__all__ = ["ce_loss", "geo_scal_loss", "sem_scal_loss", "silog_loss", "occupancy_bce_loss", "density_bce_loss",
           "binary_occupancy", "multiscale_labels", "level_weights"]
