"""Semantic scene completion metrics accumulated in one dataset-wide confusion matrix.

Both metrics keep an int64 confusion matrix ``confusion[g, p]`` = number of scored voxels with ground
truth class ``g`` predicted as class ``p``. Counts are summed over every ``update`` (and over ranks by
``all_reduce``), and the ratios are taken once at the end, so a dataset is scored as one big volume,
never as an average of per-sample IoUs.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from hybridocc.metrics._base import (
    as_bool_tensor,
    as_long_tensor,
    check_same_shape,
    check_state,
    nanmean,
    reduce_sum_,
    safe_ratio,
    to_float,
)

ArrayLike = Tensor | np.ndarray


class _ConfusionMetric:
    """Accumulates a (C, C) int64 confusion matrix (rows = ground truth, columns = prediction)."""

    _kind = "confusion"

    def __init__(self, num_classes: int, ignore_index: int) -> None:
        if int(num_classes) < 2:
            raise ValueError(f"num_classes must be >= 2, got {num_classes}")
        self.num_classes = int(num_classes)
        self.ignore_index = int(ignore_index)
        if 0 <= self.ignore_index < self.num_classes:
            raise ValueError(f"ignore_index {ignore_index} collides with a class id in [0, {num_classes})")
        self.confusion = torch.zeros(self.num_classes, self.num_classes, dtype=torch.int64)

    # ------------------------------------------------------------- accumulate
    def update(self, pred: ArrayLike, target: ArrayLike, mask: ArrayLike | None = None) -> None:
        """Add one batch. pred, target: integer labels of the same (any) shape; mask: same shape, bool.

        Scored voxels: ``target != ignore_index`` and (when given) ``mask``. Every scored target must be
        a class id in [0, C); every scored prediction too (predictions at unscored voxels are not read).
        """
        p = as_long_tensor(pred, "pred")
        t = as_long_tensor(target, "target").to(p.device)
        check_same_shape(p, t, "pred", "target")
        keep = t != self.ignore_index
        if mask is not None:
            m = as_bool_tensor(mask, "mask", p.device)
            check_same_shape(m, t, "mask", "target")
            keep &= m
        t = t[keep]
        p = p[keep]
        c = self.num_classes
        if t.numel() and bool(((t < 0) | (t >= c)).any()):
            bad = t[(t < 0) | (t >= c)][0].item()
            raise ValueError(f"target holds label {bad}; expected classes in [0, {c}) or ignore {self.ignore_index}")
        if p.numel() and bool(((p < 0) | (p >= c)).any()):
            bad = p[(p < 0) | (p >= c)][0].item()
            raise ValueError(f"pred holds label {bad} at a scored voxel; expected classes in [0, {c})")
        counts = torch.bincount(t * c + p, minlength=c * c).reshape(c, c)
        self.confusion += counts.cpu()

    def reset(self) -> None:
        self.confusion.zero_()

    def merge(self, other: "_ConfusionMetric") -> "_ConfusionMetric":
        """Add the counts of another metric of the same kind and class count (in place); returns self."""
        if type(other) is not type(self) or other._fields() != self._fields():
            raise ValueError(f"cannot merge {type(other).__name__}{other._fields()} into "
                             f"{type(self).__name__}{self._fields()}")
        self.confusion += other.confusion
        return self

    def all_reduce(self) -> "_ConfusionMetric":
        """Sum the confusion counts over torch.distributed ranks (no-op if not initialised); returns self."""
        reduce_sum_(self.confusion)
        return self

    # ------------------------------------------------------------------ state
    def state(self) -> dict[str, Any]:
        """Plain dict (picklable, torch.save-able) holding a copy of the counts."""
        return {"kind": self._kind, **self._fields(), "confusion": self.confusion.clone()}

    def load_state(self, state: dict[str, Any]) -> None:
        """Replace the counts by those of ``state()`` from a metric with the same settings."""
        check_state(state, self._kind, self._fields())
        conf = torch.as_tensor(state["confusion"], dtype=torch.int64)
        if conf.shape != self.confusion.shape:
            raise ValueError(f"load_state: confusion has shape {tuple(conf.shape)}, expected {tuple(self.confusion.shape)}")
        self.confusion = conf.clone()

    # --------------------------------------------------------------- helpers
    def _fields(self) -> dict[str, Any]:
        return {"num_classes": self.num_classes, "ignore_index": self.ignore_index}

    def class_iou(self) -> Tensor:
        """(C,) float64 IoU_c = TP / (G + P - TP) on the accumulated counts; NaN where G + P - TP = 0."""
        conf = self.confusion
        tp = conf.diagonal()
        return safe_ratio(tp, conf.sum(1) + conf.sum(0) - tp)

    def _binary(self, occupied: Tensor) -> tuple[float, float, float]:
        """(iou, precision, recall) of "class in occupied" vs not; NaN on zero denominators.

        occupied: (C,) bool over class ids.
        """
        conf = self.confusion
        tp = conf[occupied][:, occupied].sum()
        fp = conf[~occupied][:, occupied].sum()
        fn = conf[occupied][:, ~occupied].sum()
        return (to_float(safe_ratio(tp, tp + fp + fn)), to_float(safe_ratio(tp, tp + fp)),
                to_float(safe_ratio(tp, tp + fn)))


class SSCMetric(_ConfusionMetric):
    """SurroundOcc / SemanticKITTI semantic scene completion metric (anchors §1.12, §5.3).

    Labels: class 0 = empty, 1..C-1 = semantic classes, ``ignore_index`` (255) = not scored. ``mask``
    passed to ``update`` is an extra "score this voxel" mask (e.g. SemanticKITTI's ``~invalid``); it is
    folded into the ignore rule. Scored = ``target != ignore_index & mask``, over the whole volume.

    ``compute()`` returns Python floats:
      - ``iou``, ``precision``, ``recall``: scene completion (class-agnostic, occupied = class != 0):
        TP/(TP+FP+FN), TP/(TP+FP), TP/(TP+FN).
      - ``per_class_iou``: list of C-1 floats, entry ``i`` is class ``i + 1`` (classes 1..C-1; the empty
        class 0 is not listed). IoU_c = TP_c / (G_c + P_c - TP_c) on the accumulated counts.
      - ``miou``: mean of ``per_class_iou``.

    Absent classes (rule chosen here): a class with G_c + P_c - TP_c = 0 over the whole evaluation (never
    in the scored ground truth and never predicted there) has IoU NaN and is left out of the mean
    (nanmean). SurroundOcc computes TP/(G+P-TP) per class and takes a plain mean over classes 1..16, so
    an absent class makes its mIoU NaN; MonoScene / semantic-kitti-api add an epsilon and count it as 0.
    The three agree whenever every class occurs (true on the nuScenes and SemanticKITTI val splits);
    nanmean is the only one of them that still gives a usable number on tiny or synthetic splits.
    ``miou`` (and ``iou`` etc.) is NaN only if nothing defines it at all (e.g. before any update).
    A class that is predicted but absent from the ground truth has IoU 0 and counts in the mean.
    """

    _kind = "ssc"

    def __init__(self, num_classes: int, ignore_index: int = 255) -> None:
        super().__init__(num_classes, ignore_index)

    def compute(self) -> dict[str, Any]:
        occupied = torch.arange(self.num_classes) != 0
        iou, precision, recall = self._binary(occupied)
        per_class = self.class_iou()[1:]
        return {"iou": iou, "precision": precision, "recall": recall, "miou": nanmean(per_class),
                "per_class_iou": [float(v) for v in per_class.tolist()]}


class Occ3DMetric(_ConfusionMetric):
    """Occ3D-nuScenes mIoU (anchors §2.2, OCC ``Metric_mIoU`` with ``use_image_mask=True``).

    Labels in Occ3D's own indices: 0 = others, 1..16 semantic classes, 17 = free; ``ignore_index`` (255)
    is dropped. ``mask`` = ``mask_camera`` (bool): only voxels where it is True are scored (pass None to
    score every voxel). An 18x18 confusion matrix is accumulated over all updates; free takes part in it
    (predicting free on an occupied voxel is a false negative of that class and vice versa).

    ``compute()`` returns Python floats:
      - ``per_class_iou``: 17 floats, entry ``i`` is class ``i`` (0..16, "others" included, free left out);
        NaN for a class with zero union.
      - ``miou``: nanmean of ``per_class_iou`` (the official rule).
      - ``iou``, ``precision``, ``recall``: extra, not part of the Occ3D protocol: geometry
        (occupied = class != free) on the same masked voxels.
    """

    _kind = "occ3d"

    def __init__(self, num_classes: int = 18, free_index: int = 17, ignore_index: int = 255) -> None:
        super().__init__(num_classes, ignore_index)
        if not 0 <= int(free_index) < self.num_classes:
            raise ValueError(f"free_index {free_index} must be a class id in [0, {num_classes})")
        self.free_index = int(free_index)

    def _fields(self) -> dict[str, Any]:
        return {**super()._fields(), "free_index": self.free_index}

    def compute(self) -> dict[str, Any]:
        occupied = torch.arange(self.num_classes) != self.free_index
        iou, precision, recall = self._binary(occupied)
        per_class = self.class_iou()[occupied]
        return {"miou": nanmean(per_class), "per_class_iou": [float(v) for v in per_class.tolist()],
                "iou": iou, "precision": precision, "recall": recall}
