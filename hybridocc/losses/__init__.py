"""Losses: semantic CE (+ MonoScene/SurroundOcc scal losses), density BCE, SILog depth, multi-scale targets,
and the per-sample reduction every term of the criterion uses.

All are plain functions; shapes are in each docstring. Semantic losses accept dense (B, C, X, Y, Z) or
sparse (M, C) logits.
"""

from hybridocc.losses.class_weights import class_weights, frequency_weights
from hybridocc.losses.depth import silog_loss
from hybridocc.losses.multiscale import label_pyramid, level_weights, multiscale_labels
from hybridocc.losses.reduce import per_sample_mean
from hybridocc.losses.occupancy import density_bce_loss
from hybridocc.losses.semantic import (
    ce_loss, ce_loss_per_sample, geo_scal_loss, geo_scal_loss_per_sample, group_sum, sem_scal_loss,
    sem_scal_loss_per_sample,
)

__all__ = ["ce_loss", "geo_scal_loss", "sem_scal_loss", "ce_loss_per_sample", "geo_scal_loss_per_sample",
           "sem_scal_loss_per_sample", "group_sum", "silog_loss", "density_bce_loss", "multiscale_labels",
           "label_pyramid", "level_weights", "per_sample_mean", "class_weights", "frequency_weights"]
