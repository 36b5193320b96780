"""Evaluation metrics: SSC (SC IoU + mIoU), Occ3D camera-mask mIoU, RayIoU, depth errors. All accumulate
counts over a dataset, merge, and sum across DDP ranks with ``all_reduce()``."""

from hybridocc.metrics.depth import DepthMetric
from hybridocc.metrics.rayiou import RayIoUMetric
from hybridocc.metrics.ssc import Occ3DMetric, SSCMetric

__all__ = ["SSCMetric", "Occ3DMetric", "RayIoUMetric", "DepthMetric"]
