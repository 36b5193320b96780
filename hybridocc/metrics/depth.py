"""Depth error metrics (Eigen et al.; SceneRF ``depth_metrics.py`` definitions, anchors §3.8).

Accumulated as float64 sums over all valid pixels of all updates (pixel-pooled), so merging two halves of
a dataset gives exactly the metric of the whole. (SceneRF averages per frame; with similar pixel counts
per frame the two agree closely, but they are not identical.)
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from hybridocc.metrics._base import as_bool_tensor, check_same_shape, check_state, reduce_sum_

ArrayLike = Tensor | np.ndarray

_KEYS = ("count", "abs_rel", "sq_rel", "sq", "sq_log", "a1", "a2", "a3")


def _as_float_tensor(x: ArrayLike, name: str) -> Tensor:
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor or numpy.ndarray, got {type(x).__name__}")
    return x.detach().double()


class DepthMetric:
    """AbsRel, SqRel, RMSE, RMSE-log and δ < 1.25^k (k = 1, 2, 3) over pixels with ground truth.

    Valid pixels: ``gt > 0`` (finite) and, when given, ``valid``. Predictions are clamped to
    [min_depth, max_depth] (SceneRF: [1e-3, 80]) before any error is taken; the ground truth is not.
    A NaN prediction is kept (it turns the sums NaN rather than being hidden).

    ``compute()`` returns floats ``abs_rel`` = mean |p-g|/g, ``sq_rel`` = mean (p-g)²/g,
    ``rmse`` = sqrt(mean (p-g)²), ``rmse_log`` = sqrt(mean (ln p - ln g)²), ``a1``/``a2``/``a3`` =
    fraction with max(p/g, g/p) < 1.25, 1.25², 1.25³, and ``count`` (number of pixels); NaN when count = 0.
    """

    _kind = "depth"

    def __init__(self, max_depth: float = 80.0, min_depth: float = 1e-3) -> None:
        if not 0 < min_depth < max_depth:
            raise ValueError(f"need 0 < min_depth < max_depth, got min_depth={min_depth}, max_depth={max_depth}")
        self.min_depth = float(min_depth)
        self.max_depth = float(max_depth)
        self.sums = torch.zeros(len(_KEYS), dtype=torch.float64)

    def update(self, pred: ArrayLike, gt: ArrayLike, valid: ArrayLike | None = None) -> None:
        """pred, gt: depths in metres of the same (any) shape, e.g. (B, N, H, W) or (R,); valid: same shape bool."""
        p = _as_float_tensor(pred, "pred")
        g = _as_float_tensor(gt, "gt").to(p.device)
        check_same_shape(p, g, "pred", "gt")
        keep = (g > 0) & torch.isfinite(g)
        if valid is not None:
            v = as_bool_tensor(valid, "valid", p.device)
            check_same_shape(v, g, "valid", "gt")
            keep &= v
        g = g[keep]
        p = p[keep].clamp(self.min_depth, self.max_depth)
        diff = p - g
        ratio = torch.maximum(p / g, g / p)
        sums = torch.stack([
            torch.tensor(float(g.numel()), dtype=torch.float64, device=p.device),
            (diff.abs() / g).sum(),
            (diff.square() / g).sum(),
            diff.square().sum(),
            (p.log() - g.log()).square().sum(),
            (ratio < 1.25).sum().double(),
            (ratio < 1.25 ** 2).sum().double(),
            (ratio < 1.25 ** 3).sum().double(),
        ])
        self.sums += sums.cpu()

    def compute(self) -> dict[str, float]:
        s = dict(zip(_KEYS, self.sums.tolist()))
        n = s["count"]
        if n == 0:
            out = {k: math.nan for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")}
            out["count"] = 0.0
            return out
        return {"abs_rel": s["abs_rel"] / n, "sq_rel": s["sq_rel"] / n, "rmse": math.sqrt(s["sq"] / n),
                "rmse_log": math.sqrt(s["sq_log"] / n), "a1": s["a1"] / n, "a2": s["a2"] / n,
                "a3": s["a3"] / n, "count": n}

    def reset(self) -> None:
        self.sums.zero_()

    def merge(self, other: "DepthMetric") -> "DepthMetric":
        """Add the sums of another DepthMetric with the same clamp range (in place); returns self."""
        if not isinstance(other, DepthMetric) or self._fields() != other._fields():
            raise ValueError(f"cannot merge {type(other).__name__} into DepthMetric{self._fields()}")
        self.sums += other.sums
        return self

    def all_reduce(self) -> "DepthMetric":
        """Sum over torch.distributed ranks (no-op if not initialised); returns self."""
        reduce_sum_(self.sums)
        return self

    def state(self) -> dict[str, Any]:
        return {"kind": self._kind, **self._fields(), "sums": self.sums.clone()}

    def load_state(self, state: dict[str, Any]) -> None:
        check_state(state, self._kind, self._fields())
        sums = torch.as_tensor(state["sums"], dtype=torch.float64)
        if sums.shape != self.sums.shape:
            raise ValueError(f"load_state: sums has shape {tuple(sums.shape)}, expected {tuple(self.sums.shape)}")
        self.sums = sums.clone()

    def _fields(self) -> dict[str, Any]:
        return {"min_depth": self.min_depth, "max_depth": self.max_depth}


class RenderedDepthMetric:
    """Rendered depth of an implicit branch against LiDAR, per level it serves: one :class:`DepthMetric`
    per level over the rays whose LiDAR hit lies inside the voxel grid (where the rendering can reach it),
    plus the count of all rays and of the inside ones.

    ``update(level, rays)`` takes one level's rendered rays of a forward (``LevelOutput.rendered``, a
    ``RenderedDepth``, or a ``NerfLevelOutput``: the same depth_pred / depth_target / depth_inside);
    ``compute()`` -> [{"level" (2 = V2), "abs_rel", "rmse", "delta1", "rays", "inside_share"}]."""

    def __init__(self, levels: tuple[int, ...], max_depth: float = 80.0) -> None:
        self.levels = tuple(int(l) for l in levels)
        self.metrics = [DepthMetric(max_depth=max_depth) for _ in self.levels]
        self.rays = torch.zeros(len(self.levels), 2, dtype=torch.float64)  # [all rays, inside rays]

    def update(self, level: int, diagnostics) -> None:
        """level: the model level (0-based, V1 = 0) of ``diagnostics`` (a RenderedDepth or NerfLevelOutput)."""
        if level not in self.levels:
            raise ValueError(f"RenderedDepthMetric: level {level} is not one of {self.levels}")
        k = self.levels.index(level)
        inside = diagnostics.depth_inside
        if inside is None:
            inside = torch.ones_like(diagnostics.depth_target, dtype=torch.bool)
        self.metrics[k].update(diagnostics.depth_pred, diagnostics.depth_target, inside)
        self.rays[k] += torch.tensor([float(inside.numel()), float(inside.sum())], dtype=torch.float64)

    def all_reduce(self) -> "RenderedDepthMetric":
        for m in self.metrics:
            m.all_reduce()
        reduce_sum_(self.rays)
        return self

    def compute(self) -> list[dict[str, Any]]:
        out = []
        for k, level in enumerate(self.levels):
            m = self.metrics[k].compute()
            total, inside = (float(v) for v in self.rays[k])
            if total == 0:
                continue
            out.append({"level": level + 1, "abs_rel": m["abs_rel"], "rmse": m["rmse"], "delta1": m["a1"],
                        "rays": int(inside), "inside_share": inside / total})
        return out
