"""Semantic scene completion metrics accumulated in one dataset-wide confusion matrix.

Both metrics keep an int64 confusion matrix ``confusion[g, p]`` = number of scored voxels with ground
truth class ``g`` predicted as class ``p``. Counts are summed over every ``update`` (and over ranks by
``all_reduce``), and the ratios are taken once at the end, so a dataset is scored as one big volume,
never as an average of per-sample IoUs.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

import torch.distributed as dist

from hybridocc.metrics._base import (
    as_bool_tensor,
    as_long_tensor,
    check_same_shape,
    check_state,
    nanmean,
    reduce_max_,
    reduce_sum_,
    safe_ratio,
    to_float,
)

ArrayLike = Tensor | np.ndarray


class _ConfusionMetric:
    """Accumulates a (C, C) int64 confusion matrix (rows = ground truth, columns = prediction), and per z-layer
    of the volume (the last dim of pred / target) the scored voxels' [TP, GT, Pred] occupied counts, occupied
    = class != ``empty_index``: ``height_counts`` (Z, 3) int64, sized at the first update.

    ground_classes: the class ids of the ground (flat classes: road, sidewalk, terrain, ...), for the
    ``non_ground`` result: SC IoU between GT voxels of non-ground classes and predicted voxels of non-ground
    classes (empty and ground both count as "not"); None = no such result."""

    _kind = "confusion"
    empty_index = 0

    def __init__(self, num_classes: int, ignore_index: int, ground_classes: Sequence[int] | None = None) -> None:
        if int(num_classes) < 2:
            raise ValueError(f"num_classes must be >= 2, got {num_classes}")
        self.num_classes = int(num_classes)
        self.ignore_index = int(ignore_index)
        if 0 <= self.ignore_index < self.num_classes:
            raise ValueError(f"ignore_index {ignore_index} collides with a class id in [0, {num_classes})")
        self.ground_classes = None if ground_classes is None else tuple(sorted({int(c) for c in ground_classes}))
        if self.ground_classes is not None and any(not 0 <= c < self.num_classes for c in self.ground_classes):
            raise ValueError(f"ground_classes {list(self.ground_classes)}: expected class ids in [0, {num_classes})")
        self.confusion = torch.zeros(self.num_classes, self.num_classes, dtype=torch.int64)
        self.height_counts = torch.zeros(0, 3, dtype=torch.int64)
        self._layers_off = False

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
        volume = (p, t)  # full shape, for the per-layer counts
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
        self._add_layers(*volume, keep)

    def _add_layers(self, pred: Tensor, target: Tensor, keep: Tensor) -> None:
        """Add the (Z, 3) [TP, GT, Pred] occupied counts per z-layer (last dim) over the ``keep`` voxels of a
        volume (ndim >= 3). Updates whose layer count differs from the first volume's (or that are not
        volumes) turn the per-layer results off (``height_counts`` (0, 3), ``by_height`` None)."""
        z = target.shape[-1] if target.ndim >= 3 else 0
        if self._layers_off or z == 0 or (self.height_counts.shape[0] not in (0, z)):
            self._layers_off = True
            self.height_counts = torch.zeros(0, 3, dtype=torch.int64)
            return
        gt = (target != self.empty_index) & keep
        pr = (pred != self.empty_index) & keep
        dims = tuple(range(target.ndim - 1))
        counts = torch.stack([(gt & pr).sum(dims), gt.sum(dims), pr.sum(dims)], 1).cpu()  # (Z, 3)
        self.height_counts = counts if self.height_counts.shape[0] == 0 else self.height_counts + counts

    def height_summary(self) -> tuple[list[dict[str, Any]] | None, dict[str, Any] | None]:
        """-> ``by_height``: [{"z", "iou", "gt", "pred"}] per z-layer (SC IoU of the layer and its occupied
        voxel counts in GT and prediction over the scored voxels), and ``above_ground``: {"iou", "gt", "pred"}
        pooled over the layers z >= 1; (None, None) without volume updates of one layer count."""
        h = self.height_counts
        if h.shape[0] == 0:
            return None, None
        rows = [{"z": z, "iou": to_float(safe_ratio(h[z, 0], h[z, 1] + h[z, 2] - h[z, 0])), "gt": int(h[z, 1]),
                 "pred": int(h[z, 2])} for z in range(h.shape[0])]
        up = h[1:].sum(0) if h.shape[0] > 1 else torch.zeros(3, dtype=torch.int64)
        above = {"iou": to_float(safe_ratio(up[0], up[1] + up[2] - up[0])), "gt": int(up[1]), "pred": int(up[2])}
        return rows, above

    def non_ground(self) -> dict[str, Any] | None:
        """{"iou", "precision", "recall"} of "class is neither empty nor ground" (GT vs prediction) on the
        confusion counts; None without ``ground_classes``."""
        if self.ground_classes is None:
            return None
        flag = torch.ones(self.num_classes, dtype=torch.bool)
        flag[self.empty_index] = False
        flag[list(self.ground_classes)] = False
        iou, precision, recall = self._binary(flag)
        return {"iou": iou, "precision": precision, "recall": recall}

    def _geometry_results(self) -> dict[str, Any]:
        rows, above = self.height_summary()
        return {"by_height": rows, "above_ground": above, "non_ground": self.non_ground()}

    def reset(self) -> None:
        self.confusion.zero_()
        self.height_counts = torch.zeros(0, 3, dtype=torch.int64)
        self._layers_off = False

    def merge(self, other: "_ConfusionMetric") -> "_ConfusionMetric":
        """Add the counts of another metric of the same kind and class count (in place); returns self."""
        if type(other) is not type(self) or other._fields() != self._fields():
            raise ValueError(f"cannot merge {type(other).__name__}{other._fields()} into "
                             f"{type(self).__name__}{self._fields()}")
        mine, theirs = self.height_counts, other.height_counts
        if self._layers_off or other._layers_off or (mine.shape[0] and theirs.shape[0] and mine.shape != theirs.shape):
            self._layers_off, self.height_counts = True, torch.zeros(0, 3, dtype=torch.int64)
        elif theirs.shape[0]:
            self.height_counts = theirs.clone() if mine.shape[0] == 0 else mine + theirs
        self.confusion += other.confusion
        return self

    def all_reduce(self) -> "_ConfusionMetric":
        """Sum the confusion counts over torch.distributed ranks (no-op if not initialised); returns self.
        Every rank must have seen volumes of the same z-layer count (a rank without updates takes it from
        the others through a max-reduction of the layer count)."""
        reduce_sum_(self.confusion)
        if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
            z = torch.tensor([self.height_counts.shape[0]], dtype=torch.int64)
            reduce_max_(z)
            if self.height_counts.shape[0] == 0 and int(z) > 0:
                self.height_counts = torch.zeros(int(z), 3, dtype=torch.int64)
        reduce_sum_(self.height_counts)
        return self

    # ------------------------------------------------------------------ state
    def state(self) -> dict[str, Any]:
        """Plain dict (picklable, torch.save-able) holding a copy of the counts."""
        return {"kind": self._kind, **self._fields(), "confusion": self.confusion.clone(),
                "height_counts": self.height_counts.clone()}

    def load_state(self, state: dict[str, Any]) -> None:
        """Replace the counts by those of ``state()`` from a metric with the same settings."""
        check_state(state, self._kind, self._fields())
        conf = torch.as_tensor(state["confusion"], dtype=torch.int64)
        if conf.shape != self.confusion.shape:
            raise ValueError(f"load_state: confusion has shape {tuple(conf.shape)}, expected {tuple(self.confusion.shape)}")
        self.confusion = conf.clone()
        heights = torch.as_tensor(state.get("height_counts", torch.zeros(0, 3)), dtype=torch.int64)
        if heights.ndim != 2 or heights.shape[1] != 3:
            raise ValueError(f"load_state: height_counts has shape {tuple(heights.shape)}, expected (Z, 3)")
        self.height_counts = heights.clone()

    # --------------------------------------------------------------- helpers
    def _fields(self) -> dict[str, Any]:
        out = {"num_classes": self.num_classes, "ignore_index": self.ignore_index}
        if self.ground_classes is not None:
            out["ground_classes"] = list(self.ground_classes)
        return out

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


RANGE_EDGES = (0.0, 20.0, 35.0)
"""Range-band edges (metres of horizontal distance to the grid origin) of ``default_range_bands``."""


def default_range_bands(grid) -> tuple[tuple[float, float], ...]:
    """0-20, 20-35 and 35-R m, R = the grid's horizontal half extent (min over x, y of the larger of
    |lo| and |hi|) when it exceeds 35 m (nuScenes' +-50 m grid: 35-50), else 35-inf ("35+": the synthetic
    +-25.6 m grid, whose corners reach 36.2 m). Voxels beyond the last band are in no band."""
    lo, hi = np.asarray(grid.lo, dtype=np.float64), np.asarray(grid.hi, dtype=np.float64)
    half = float(min(max(abs(lo[0]), abs(hi[0])), max(abs(lo[1]), abs(hi[1]))))
    last = half if half > RANGE_EDGES[-1] else math.inf
    edges = list(RANGE_EDGES) + [last]
    return tuple((edges[i], edges[i + 1]) for i in range(len(edges) - 1))


def band_name(lo: float, hi: float) -> str:
    """(0, 20) -> "0-20"; (35, inf) -> "35+"."""
    return f"{lo:g}+" if math.isinf(hi) else f"{lo:g}-{hi:g}"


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
      - ``visible`` / ``occluded``: ``{"iou", "miou", "per_class_iou"}`` (same definitions) on the scored
        voxels where the ``visible`` mask given to ``update`` is True / False (a camera-visibility mask,
        e.g. the synthetic or Occ3D ``mask_camera``); None when no update carried a visibility mask.
      - ``range``: ``{"0-20": {"iou", "miou"}, "20-35": {...}, "35+" or "35-50": {...}}`` on the scored
        voxels whose centre's horizontal distance to the grid origin, sqrt(x^2 + y^2), lies in
        [lo, hi) of each band (``range_bands``, default ``default_range_bands(grid)``); None without a
        grid. Needs pred / target whose last three dims are ``grid.shape``.
      Every count behind these is summed over updates and ranks like the main confusion matrix; in JSON
      (hybridocc.fileio) an undefined value (NaN) is written as null.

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

    def __init__(self, num_classes: int, ignore_index: int = 255, grid=None,
                 range_bands: Sequence[tuple[float, float]] | None = None,
                 ground_classes: Sequence[int] | None = None) -> None:
        super().__init__(num_classes, ignore_index, ground_classes)
        c = self.num_classes
        self.visibility_confusion = torch.zeros(2, c, c, dtype=torch.int64)
        """[0] visible, [1] occluded voxels' confusion counts."""
        self.grid_shape: tuple[int, ...] | None = None
        self.range_bands: tuple[tuple[float, float], ...] = ()
        self._band_index: Tensor | None = None
        if grid is None and range_bands is not None:
            raise ValueError("SSCMetric: range_bands needs a grid (the voxel centres' distances come from it)")
        if grid is not None:
            bands = default_range_bands(grid) if range_bands is None else tuple(
                (float(a), float(b)) for a, b in range_bands)
            if not bands or any(not (0 <= a < b) for a, b in bands):
                raise ValueError(f"SSCMetric: range_bands must be non-empty (lo, hi) pairs with 0 <= lo < hi, got {bands}")
            self.range_bands = bands
            self.grid_shape = tuple(int(v) for v in grid.shape)
            centres = np.asarray(grid.centers_numpy(), dtype=np.float64)
            dist = torch.from_numpy(np.hypot(centres[..., 0], centres[..., 1]))
            index = torch.full(self.grid_shape, -1, dtype=torch.int64)
            for k, (a, b) in enumerate(bands):  # first matching band wins on overlapping bands
                index[(dist >= a) & (dist < b) & (index < 0)] = k
            self._band_index = index
        self.range_confusion = torch.zeros(len(self.range_bands), c, c, dtype=torch.int64)

    def _fields(self) -> dict[str, Any]:
        return {**super()._fields(), "grid_shape": None if self.grid_shape is None else list(self.grid_shape),
                "range_bands": [list(b) for b in self.range_bands]}

    def update(self, pred: ArrayLike, target: ArrayLike, mask: ArrayLike | None = None,
               visible: ArrayLike | None = None) -> None:
        """Add one batch (see the base class); ``visible`` (same shape, bool) splits the scored voxels into
        visible / occluded for the ``visible`` / ``occluded`` results."""
        before, before_h = self.confusion.clone(), self.height_counts.clone()
        super().update(pred, target, mask)  # validates everything first
        if visible is None and self._band_index is None:
            return
        p = as_long_tensor(pred, "pred")
        t = as_long_tensor(target, "target").to(p.device)
        keep = t != self.ignore_index
        if mask is not None:
            keep &= as_bool_tensor(mask, "mask", p.device)
        c = self.num_classes
        try:
            if visible is not None:
                v = as_bool_tensor(visible, "visible", p.device)
                check_same_shape(v, t, "visible", "target")
                for k, sel in enumerate((keep & v, keep & ~v)):
                    self.visibility_confusion[k] += _confusion(t[sel], p[sel], c)
            if self._band_index is not None:
                if tuple(t.shape[-3:]) != self.grid_shape:
                    raise ValueError(f"target has shape {tuple(t.shape)}; range bands need the grid's "
                                     f"{self.grid_shape} as the last three dims")
                band = self._band_index.to(p.device).expand(t.shape)
                for k in range(len(self.range_bands)):
                    sel = keep & (band == k)
                    self.range_confusion[k] += _confusion(t[sel], p[sel], c)
        except ValueError:
            self.confusion.copy_(before)  # an update is all or nothing
            self.height_counts = before_h
            raise

    def reset(self) -> None:
        super().reset()
        self.visibility_confusion.zero_()
        self.range_confusion.zero_()

    def merge(self, other: "SSCMetric") -> "SSCMetric":
        super().merge(other)
        self.visibility_confusion += other.visibility_confusion
        self.range_confusion += other.range_confusion
        return self

    def all_reduce(self) -> "SSCMetric":
        super().all_reduce()
        reduce_sum_(self.visibility_confusion)
        reduce_sum_(self.range_confusion)
        return self

    def state(self) -> dict[str, Any]:
        return {**super().state(), "visibility_confusion": self.visibility_confusion.clone(),
                "range_confusion": self.range_confusion.clone()}

    def load_state(self, state: dict[str, Any]) -> None:
        super().load_state(state)
        for key in ("visibility_confusion", "range_confusion"):
            want = getattr(self, key)
            got = torch.as_tensor(state.get(key, torch.zeros_like(want)), dtype=torch.int64)
            if got.shape != want.shape:
                raise ValueError(f"load_state: {key} has shape {tuple(got.shape)}, expected {tuple(want.shape)}")
            setattr(self, key, got.clone())

    def compute(self) -> dict[str, Any]:
        out = _ssc_summary(self.confusion)
        vis = self.visibility_confusion
        seen = bool(vis.sum() > 0)
        out["visible"] = _ssc_summary(vis[0], per_class=True, short=True) if seen else None
        out["occluded"] = _ssc_summary(vis[1], per_class=True, short=True) if seen else None
        out["range"] = None if self.grid_shape is None else {
            band_name(a, b): _ssc_summary(self.range_confusion[k], per_class=False, short=True)
            for k, (a, b) in enumerate(self.range_bands)}
        out.update(self._geometry_results())
        return out


def _confusion(t: Tensor, p: Tensor, c: int) -> Tensor:
    """(C, C) int64 counts of (target, pred) pairs (already validated), on the CPU."""
    return torch.bincount(t * c + p, minlength=c * c).reshape(c, c).cpu()


def _ssc_summary(conf: Tensor, per_class: bool = True, short: bool = False) -> dict[str, Any]:
    """SC IoU (+ precision / recall unless short), mIoU over classes 1..C-1 and per-class IoU of a
    (C, C) confusion matrix (class 0 = empty)."""
    c = conf.shape[0]
    occupied = torch.arange(c) != 0
    tp = conf[occupied][:, occupied].sum()
    fp = conf[~occupied][:, occupied].sum()
    fn = conf[occupied][:, ~occupied].sum()
    diag = conf.diagonal()
    per = safe_ratio(diag, conf.sum(1) + conf.sum(0) - diag)[1:]
    out: dict[str, Any] = {"iou": to_float(safe_ratio(tp, tp + fp + fn))}
    if not short:
        out["precision"] = to_float(safe_ratio(tp, tp + fp))
        out["recall"] = to_float(safe_ratio(tp, tp + fn))
    out["miou"] = nanmean(per)
    if per_class:
        out["per_class_iou"] = [float(v) for v in per.tolist()]
    return out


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

    def __init__(self, num_classes: int = 18, free_index: int = 17, ignore_index: int = 255,
                 ground_classes: Sequence[int] | None = None) -> None:
        super().__init__(num_classes, ignore_index, ground_classes)
        if not 0 <= int(free_index) < self.num_classes:
            raise ValueError(f"free_index {free_index} must be a class id in [0, {num_classes})")
        self.free_index = int(free_index)
        self.empty_index = self.free_index

    def _fields(self) -> dict[str, Any]:
        return {**super()._fields(), "free_index": self.free_index}

    def compute(self) -> dict[str, Any]:
        occupied = torch.arange(self.num_classes) != self.free_index
        iou, precision, recall = self._binary(occupied)
        per_class = self.class_iou()[occupied]
        return {"miou": nanmean(per_class), "per_class_iou": [float(v) for v in per_class.tolist()],
                "iou": iou, "precision": precision, "recall": recall, **self._geometry_results()}
