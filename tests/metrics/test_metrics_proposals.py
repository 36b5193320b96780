"""Per-level recall of the query set and the implicit-only share, from LevelOutput."""

from __future__ import annotations

import json

import pytest
import torch

from hybridocc.geometry import VoxelGrid
from hybridocc.metrics.proposals import ProposalRecall, format_proposals
from hybridocc.model.outputs import LevelOutput, LevelPrediction, ProposalStats
from hybridocc.model.transformer.queries import QuerySet

GRID = VoxelGrid((0.0, 0.0, 0.0), (4.0, 2.0, 1.0), (4, 2, 1))


def _level(selected, explicit, implicit):
    sel = torch.tensor(selected, dtype=torch.bool).reshape(1, 4, 2, 1)
    qs = QuerySet.from_mask(sel, GRID)
    lv = LevelOutput(LevelPrediction(qs, torch.zeros(qs.size, 3)))
    lv.explicit = torch.tensor(explicit, dtype=torch.bool).reshape(1, 4, 2, 1)
    lv.implicit_mask = torch.tensor(implicit, dtype=torch.bool).reshape(1, 4, 2, 1)
    lv.stats = ProposalStats(int(lv.explicit.sum()), int(lv.implicit_mask.sum()), qs.size, 8)
    return lv


def test_counts_recall_and_implicit_share_over_batches():
    m = ProposalRecall(num_levels=2)
    # V1 is dense: no stats, not reported
    v1 = LevelOutput(LevelPrediction(QuerySet.dense(GRID, 1, torch.device("cpu")), torch.zeros(8, 3)))
    labels = torch.tensor([1, 0, 2, 255, 0, 3, 0, 0]).reshape(1, 4, 2, 1)  # occupied: voxels 0, 2, 5
    #            voxel:  0  1  2  3  4  5  6  7
    sel = [1, 1, 0, 0, 1, 1, 0, 0]
    exp = [1, 1, 0, 0, 0, 0, 0, 0]
    imp = [0, 1, 0, 0, 1, 1, 0, 0]  # 4 and 5 only from the NeRF branch
    m.update([v1, _level(sel, exp, imp)], [labels, labels])
    m.update([v1, _level([1] * 8, [1] * 8, [0] * 8)], [labels, labels])
    rows = m.compute()
    assert [r["level"] for r in rows] == [2]  # V1 (dense, no proposals) is not reported
    r = rows[0]
    assert r["occupied"] == 6 and r["recall"] == pytest.approx((2 + 3) / 6)
    assert r["implicit_only_share"] == pytest.approx(2 / (4 + 8))
    assert r["queries_per_sample"] == pytest.approx(6.0)
    json.dumps(rows, allow_nan=False)  # strict JSON
    assert "V2: recall 83.3%" in format_proposals(rows)


def test_no_occupied_voxels_gives_null_recall_and_merges_like_counts():
    a, b = ProposalRecall(2), ProposalRecall(2)
    v1 = LevelOutput(LevelPrediction(QuerySet.dense(GRID, 1, torch.device("cpu")), torch.zeros(8, 3)))
    empty = torch.zeros(1, 4, 2, 1, dtype=torch.long)
    a.update([v1, _level([0] * 8, [0] * 8, [0] * 8)], [empty, empty])
    assert a.compute()[0]["recall"] is None and a.compute()[0]["implicit_only_share"] is None
    full = torch.ones(1, 4, 2, 1, dtype=torch.long)
    b.update([v1, _level([1] * 4 + [0] * 4, [0] * 8, [1] * 8)], [full, full])
    a.counts += b.counts  # what all_reduce does over ranks
    r = a.compute()[0]
    assert r["recall"] == pytest.approx(0.5) and r["implicit_only_share"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="ProposalRecall"):
        a.update([v1], [empty])
