"""What the query proposals miss: per level, the recall of the selected query set against the ground truth
(a GT-occupied voxel outside Q_l,s is predicted empty and can never be recovered at that level) and the
share of the queries that only the implicit (NeRF) branch proposed. Counts, summed over the dataset and
over torch.distributed ranks like the confusion metrics; ``compute`` turns them into ratios.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from hybridocc.metrics._base import reduce_sum_

FIELDS = ("occupied", "covered", "queries", "implicit_only", "samples")
"""Per-level counts: GT-occupied voxels (labels 1..254), those inside the query set, queries, queries in
O_imp but not in O_exp, samples seen."""


class _LevelCounts:
    """float64 counts (num_levels, len(fields)) per model level and which levels were seen, summed over the
    dataset and over torch.distributed ranks."""

    fields: tuple[str, ...] = ()

    def __init__(self, num_levels: int = 4) -> None:
        self.num_levels = int(num_levels)
        self.counts = torch.zeros(self.num_levels, len(self.fields), dtype=torch.float64)
        self.seen = torch.zeros(self.num_levels, dtype=torch.float64)
        """1 for levels that had something to count (V2..V4), else 0; summed over ranks too."""

    def _check(self, levels, labels) -> None:
        if len(levels) != self.num_levels or len(labels) != self.num_levels:
            raise ValueError(f"{type(self).__name__}: need {self.num_levels} levels and label levels, "
                             f"got {len(levels)}, {len(labels)}")

    def all_reduce(self):
        """Sum the counts over torch.distributed ranks (no-op if not initialised); returns self."""
        reduce_sum_(self.counts)
        reduce_sum_(self.seen)
        return self


class ProposalRecall(_LevelCounts):
    """Accumulates per-level proposal counts from ``HybridOccOutput.levels`` and the batch's label pyramid."""

    fields = FIELDS

    def update(self, levels, labels: list[Tensor]) -> None:
        """levels: the output's LevelOutput list; labels: the batch's label pyramid (B, X_l, Y_l, Z_l) per level."""
        self._check(levels, labels)
        for l, (level, lab) in enumerate(zip(levels, labels)):
            if level.stats is None or level.queries is None:
                continue
            qs = level.queries
            selected = qs.scatter_dense(torch.ones(qs.size, dtype=torch.bool, device=lab.device), False)  # (B, X, Y, Z)
            occupied = (lab >= 1) & (lab <= 254)
            implicit_only = torch.zeros_like(selected)
            if level.implicit_mask is not None:
                explicit = level.explicit if level.explicit is not None else torch.zeros_like(selected)
                implicit_only = selected & level.implicit_mask.to(selected.device) & ~explicit.to(selected.device)
            row = torch.tensor([float(occupied.sum()), float((occupied & selected).sum()), float(qs.size),
                                float(implicit_only.sum()), float(lab.shape[0])], dtype=torch.float64)
            self.counts[l] += row
            self.seen[l] = 1.0

    def compute(self) -> list[dict[str, Any]]:
        """[{"level": l (1-based, 2 = V2), "recall", "implicit_only_share", "queries_per_sample", "occupied"}, ...]
        for the levels with proposals; ratios are None (JSON null) when their denominator is 0."""
        out = []
        for l in range(self.num_levels):
            if float(self.seen[l]) == 0:
                continue
            occ, cov, q, imp, n = (float(v) for v in self.counts[l])
            out.append({"level": l + 1, "recall": cov / occ if occ else None,
                        "implicit_only_share": imp / q if q else None,
                        "queries_per_sample": q / n if n else None, "occupied": int(occ)})
        return out


def format_proposals(rows: list[dict[str, Any]]) -> str:
    """One line per level for the eval summary."""
    def pct(v):
        return "n/a" if v is None else f"{100 * v:.1f}%"

    return "\n".join(f"proposals V{r['level']}: recall {pct(r['recall'])} of {r['occupied']} occupied voxels, "
                     f"implicit-only {pct(r['implicit_only_share'])} of the queries, "
                     f"{r['queries_per_sample'] or 0:.0f} queries per sample" for r in rows)


NERF_FIELDS = ("tp", "pred", "gt", "samples", "missed", "recovered")
"""Per-level counts of the implicit proposals alone: O_imp voxels that are GT-occupied, O_imp voxels, GT-occupied
voxels (labelled voxels only: label 255 is not scored), samples seen; GT-occupied voxels outside O_exp (where the
level has one), and those of them in O_imp: what the hybrid union Q[O_imp] ∪ Q[O_exp] can add."""


class NerfProposalMetric(_LevelCounts):
    """Precision and recall of the implicit (NeRF) occupancy O_imp alone against the level's GT occupancy.

    Fed with ``LevelOutput.implicit_measured`` (O_imp of the field at every voxel, whatever the proposal's
    speed switches) where present, else ``LevelOutput.implicit_mask``; levels without either are skipped.
    ``recall_beyond_explicit`` is the recall of O_imp on the GT-occupied voxels that O_exp (``LevelOutput.explicit``)
    misses, the only voxels the implicit proposals can add to the query set."""

    fields = NERF_FIELDS

    def update(self, levels, labels: list[Tensor]) -> None:
        """levels: the output's LevelOutput list; labels: the batch's label pyramid (B, X_l, Y_l, Z_l) per level."""
        self._check(levels, labels)
        for l, (level, lab) in enumerate(zip(levels, labels)):
            pred = level.implicit_measured if level.implicit_measured is not None else level.implicit_mask
            if pred is None:
                continue
            if tuple(pred.shape) != tuple(lab.shape):
                raise ValueError(f"NerfProposalMetric: level {l + 1} proposals {tuple(pred.shape)} do not match "
                                 f"its labels {tuple(lab.shape)}")
            pred = pred.to(lab.device)
            known = lab != 255
            occupied = (lab >= 1) & (lab <= 254)
            p = pred & known
            explicit = level.explicit
            missed = occupied & ~explicit.to(lab.device) if explicit is not None else torch.zeros_like(occupied)
            row = torch.tensor([float((p & occupied).sum()), float(p.sum()), float(occupied.sum()),
                                float(lab.shape[0]), float(missed.sum()), float((missed & p).sum())],
                               dtype=torch.float64)
            self.counts[l] += row
            self.seen[l] = 1.0

    def compute(self) -> list[dict[str, Any]]:
        """[{"level" (2 = V2), "precision", "recall", "pred_per_sample", "gt_per_sample", "recall_beyond_explicit",
        "missed_per_sample"}] for the levels with implicit proposals; ratios None (JSON null) on a zero
        denominator (``recall_beyond_explicit`` also where O_exp misses nothing or is not known)."""
        out = []
        for l in range(self.num_levels):
            if float(self.seen[l]) == 0:
                continue
            tp, pred, gt, n, missed, recovered = (float(v) for v in self.counts[l])
            out.append({"level": l + 1, "precision": tp / pred if pred else None, "recall": tp / gt if gt else None,
                        "pred_per_sample": pred / n if n else None, "gt_per_sample": gt / n if n else None,
                        "recall_beyond_explicit": recovered / missed if missed else None,
                        "missed_per_sample": missed / n if n else None})
        return out


def format_nerf_proposals(rows: list[dict[str, Any]]) -> str:
    """One line per level for the eval summary."""
    def pct(v):
        return "n/a" if v is None else f"{100 * v:.1f}%"

    return "\n".join(f"NeRF proposals V{r['level']}: precision {pct(r['precision'])}, recall {pct(r['recall'])}, "
                     f"{r['pred_per_sample'] or 0:.0f} per sample (GT {r['gt_per_sample'] or 0:.0f}); recall "
                     f"{pct(r.get('recall_beyond_explicit'))} of the {r.get('missed_per_sample') or 0:.0f} GT voxels "
                     f"per sample that O_exp misses" for r in rows)
