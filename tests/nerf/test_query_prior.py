"""``model.nerf.query_prior``: every query of a level the NeRF branch serves starts from the field's occupancy at
its voxel (also at the explicit voxels the fast proposal mode does not evaluate), and that value changes what
the level predicts."""

from __future__ import annotations

import pytest
import torch

from hybridocc.geometry import VoxelGrid
from hybridocc.model.build import build_model
from hybridocc.model.transformer import QuerySet, TransformerLevel
from tests.helpers.tiny import tiny_batch, tiny_config

pytestmark = pytest.mark.usefixtures("single_thread")  # tests/nerf/conftest.py


def _recording(model, replace=None):
    """Wrap model.branch.forward: record per level (BranchOutput, the field at every voxel in the same cameras);
    ``replace(level, out)`` may swap the output's prior."""
    branch, calls = model.branch, {}
    forward = branch.forward

    def wrapped(level, features, views, grid, guide, targets):
        out = forward(level, features, views, grid, guide, targets)
        everywhere = torch.ones((features.shape[0], *grid.shape), dtype=torch.bool)
        reference = branch.propose(branch.level_ids.index(level), features, views, grid, voxels=everywhere)
        if replace is not None:
            out.prior = replace(level, out)
        calls[level] = (out, reference)
        return out

    branch.forward = wrapped
    return calls


def test_query_prior_is_the_field_occupancy_at_every_query_of_each_branch_level():
    torch.manual_seed(0)
    # proposals=fast (the default) leaves O_exp out of the field's evaluation: the prior must fill it in
    model = build_model(tiny_config("model.nerf.query_prior=true", "model.nerf.field_init=kaiming")).eval()
    assert model.branch.skip_explicit
    calls = _recording(model)
    with torch.no_grad():
        out = model(tiny_batch())
    assert sorted(calls) == list(model.branch.level_ids)
    filled = 0
    for l, (branch_out, reference) in calls.items():
        qs = out.levels[l].queries
        assert qs.size > 0
        explicit = out.levels[l].explicit
        assert torch.equal(branch_out.occupancy[explicit], torch.zeros(int(explicit.sum())))  # fast: 0 at O_exp
        torch.testing.assert_close(qs.gather_dense(branch_out.prior), qs.gather_dense(reference))
        filled += int((branch_out.prior[explicit] > 0).sum())
        assert model.transformer[l].prior is not None
    assert filled > 0
    assert model.transformer[0].prior is None  # V1: no branch there


def test_query_prior_changes_the_predictions_and_trains_its_embedding():
    torch.manual_seed(0)
    model = build_model(tiny_config("model.nerf.query_prior=true", "model.transformer.dropout=0.0")).eval()
    batch = tiny_batch()
    logits = {}
    for value in (0.0, 1.0):
        _recording(model, replace=lambda level, o, v=value: torch.full_like(o.prior, v))
        with torch.no_grad():
            out = model(batch)
        logits[value] = [out.levels[l].prediction.logits for l in (1, 2, 3)]
        del model.branch.forward  # the class's forward again
    # the same V2 queries (children of V1, which the prior does not touch), other V2 logits
    assert logits[0.0][0].shape == logits[1.0][0].shape
    assert not torch.allclose(logits[0.0][0], logits[1.0][0])
    model.train()
    out = model(batch)
    sum(lv.prediction.logits.sum() for lv in out.levels[1:]).backward()
    for l in (1, 2, 3):
        grads = [p.grad for p in model.transformer[l].prior.parameters()]
        assert all(g is not None for g in grads) and any(float(g.abs().sum()) > 0 for g in grads)


def test_without_query_prior_the_model_has_no_prior_modules_and_the_branch_no_prior():
    torch.manual_seed(0)
    model = build_model(tiny_config()).eval()
    assert all(level.prior is None for level in model.transformer)
    calls = _recording(model)
    with torch.no_grad():
        model(tiny_batch())
    assert all(o.prior is None for o, _ in calls.values())


@pytest.mark.parametrize("switch", ["model.nerf.enabled=false", "model.transformer.enabled=false"])
def test_query_prior_needs_both_branches(switch):
    with pytest.raises(ValueError, match="model.nerf.query_prior=true"):
        build_model(tiny_config("model.nerf.query_prior=true", switch))


def test_transformer_level_refuses_a_missing_or_unexpected_prior():
    grid = VoxelGrid((0.0, 0.0, 0.0), (4.0, 4.0, 2.0), (4, 4, 2))
    with pytest.raises(ValueError, match="dense first level"):
        TransformerLevel(grid, 8, 16, None, 1, 2, 2, 2, 0.0, 3, 1, prior=True)
    level = TransformerLevel(grid, 8, 16, 16, 1, 2, 2, 2, 0.0, 3, 1, prior=True)
    qs = QuerySet.from_mask(torch.ones(1, *grid.shape, dtype=torch.bool), grid)
    prev = (torch.zeros(0, 16), QuerySet.from_mask(torch.zeros(1, 2, 2, 1, dtype=torch.bool), grid.coarser(2)))
    feats = torch.zeros(1, 1, 8, 4, 4)
    with pytest.raises(ValueError, match="needs the queries' prior"):
        level(feats, qs, None, prev)
    with pytest.raises(ValueError, match="one value per query"):
        level(feats, qs, None, prev, torch.zeros(3))
    plain = TransformerLevel(grid, 8, 16, 16, 1, 2, 2, 2, 0.0, 3, 1)
    with pytest.raises(ValueError, match="built with prior=False"):
        plain(feats, qs, None, prev, torch.zeros(qs.size))
