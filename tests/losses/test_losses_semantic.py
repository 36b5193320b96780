"""ce_loss, geo_scal_loss, sem_scal_loss: against torch / hand-computed values / a loop reference."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from hybridocc.losses import ce_loss, geo_scal_loss, sem_scal_loss


def _logits_for_probs(probs: list[list[float]]) -> torch.Tensor:
    """Logits whose softmax is exactly ``probs`` (rows), as a sparse (M, C) tensor."""
    return torch.tensor(probs, dtype=torch.float64).log().float()


def test_ce_matches_torch_and_manual_with_ignore():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 5, 4, 3, 2, generator=g)
    target = torch.randint(0, 5, (2, 4, 3, 2), generator=g)
    target[0, 0] = 255
    got = ce_loss(logits, target)
    assert torch.allclose(got, F.cross_entropy(logits, target, ignore_index=255))
    logp = logits.log_softmax(1).movedim(1, -1).reshape(-1, 5)
    t = target.reshape(-1)
    keep = t != 255
    manual = -logp[keep, t[keep]].mean()
    assert torch.allclose(got, manual, atol=1e-6)
    w = torch.tensor([0.1, 1.0, 2.0, 0.5, 3.0])
    manual_w = (-logp[keep, t[keep]] * w[t[keep]]).sum() / w[t[keep]].sum()
    assert torch.allclose(ce_loss(logits, target, class_weights=w), manual_w, atol=1e-6)
    # sparse form: same voxels as (M, C)
    assert torch.allclose(ce_loss(logits.movedim(1, -1).reshape(-1, 5), t), got)


def test_ce_all_ignored_is_zero_with_grad_and_bad_shapes_raise():
    logits = torch.randn(3, 4, requires_grad=True)
    loss = ce_loss(logits, torch.full((3,), 255))
    loss.backward()
    assert loss.item() == 0.0 and torch.equal(logits.grad, torch.zeros(3, 4))
    with pytest.raises(ValueError, match="target shape"):
        ce_loss(torch.randn(2, 4, 3), torch.zeros(2, 4, dtype=torch.long))
    with pytest.raises(ValueError, match="class_weights"):
        ce_loss(torch.randn(3, 4), torch.zeros(3, dtype=torch.long), class_weights=[1.0, 2.0])


# Two supervised voxels (A occupied class 1, B empty) + one ignored voxel with arbitrary probabilities.
PROBS = [[0.2, 0.8], [0.7, 0.3], [0.01, 0.99]]
TARGET = torch.tensor([1, 0, 255])


def test_geo_scal_two_voxels_by_hand():
    # p_o = [0.8, 0.3]: precision 0.8/1.1, recall 0.8/1, specificity p_e(B)/1 = 0.7
    expect = -math.log(0.8 / 1.1) - math.log(0.8) - math.log(0.7)
    assert geo_scal_loss(_logits_for_probs(PROBS), TARGET).item() == pytest.approx(expect, rel=1e-5)


def test_sem_scal_two_voxels_by_hand():
    # class 0: p = [0.2, 0.7], t = [0, 1]: precision 0.7/0.9, recall 0.7, specificity 0.8/1
    # class 1: p = [0.8, 0.3], t = [1, 0]: precision 0.8/1.1, recall 0.8, specificity 0.7/1
    c0 = -math.log(0.7 / 0.9) - math.log(0.7) - math.log(0.8)
    c1 = -math.log(0.8 / 1.1) - math.log(0.8) - math.log(0.7)
    assert sem_scal_loss(_logits_for_probs(PROBS), TARGET).item() == pytest.approx((c0 + c1) / 2, rel=1e-5)


def test_perfect_prediction_is_near_zero():
    target = torch.tensor([[0, 1, 2], [2, 0, 255]])  # (B=2, 3 voxels), dense with 1 spatial dim
    logits = 30.0 * F.one_hot(target.clamp_max(2), 3).movedim(-1, 1).float()
    assert geo_scal_loss(logits, target).item() < 1e-5
    assert sem_scal_loss(logits, target).item() < 1e-5
    assert ce_loss(logits, target).item() < 1e-5


def _monoscene_reference(probs: torch.Tensor, target: torch.Tensor) -> tuple[float, float]:
    """Slow loop transcription of anchors §1.10 (skip rule for zero denominators)."""
    keep = target != 255
    p, t = probs[keep].double(), target[keep]
    po, to = 1 - p[:, 0], (t != 0).double()
    terms = []
    for num, den in [((po * to).sum(), po.sum()), ((po * to).sum(), to.sum()),
                     (((1 - po) * (1 - to)).sum(), (1 - to).sum())]:
        if den > 0:
            terms.append(-math.log(num / den))
    geo = sum(terms)
    losses = []
    for c in range(p.shape[1]):
        tc = (t == c).double()
        if tc.sum() == 0:
            continue
        pc = p[:, c]
        lc = 0.0
        if pc.sum() > 0:
            lc -= math.log((pc * tc).sum() / pc.sum())
        lc -= math.log((pc * tc).sum() / tc.sum())
        if (1 - tc).sum() > 0:
            lc -= math.log(((1 - pc) * (1 - tc)).sum() / (1 - tc).sum())
        losses.append(lc)
    return geo, sum(losses) / len(losses)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_scal_losses_match_loop_reference_dense(seed):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(2, 6, 4, 4, 2, generator=g, dtype=torch.float64).float()
    target = torch.randint(0, 4, (2, 4, 4, 2), generator=g)  # classes 4, 5 absent from the target
    target[torch.rand(target.shape, generator=g) < 0.2] = 255
    geo, sem = _monoscene_reference(logits.softmax(1).movedim(1, -1), target)
    assert geo_scal_loss(logits, target).item() == pytest.approx(geo, rel=1e-5)
    assert sem_scal_loss(logits, target).item() == pytest.approx(sem, rel=1e-5)


def test_scal_losses_guard_empty_denominators():
    logits = torch.randn(4, 3, requires_grad=True)
    all_empty = torch.zeros(4, dtype=torch.long)  # no occupied voxel: recall term undefined
    for fn in (geo_scal_loss, sem_scal_loss):
        loss = fn(logits, all_empty)
        (grad,) = torch.autograd.grad(loss, logits)
        assert torch.isfinite(loss) and torch.isfinite(grad).all()
        loss = fn(logits, torch.full((4,), 255))
        assert loss.item() == 0.0 and loss.requires_grad


# ------------------------------------------------------------------ per-sample (batched) forms
def _batch_case(seed: int):
    """Sparse logits of 3 samples (rows interleaved, not sorted), some ignored rows, sample 2 all ignored."""
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(40, 5, generator=g, dtype=torch.float64).float().requires_grad_()
    target = torch.randint(0, 5, (40,), generator=g)
    sample = torch.randint(0, 2, (40,), generator=g)
    sample[::7] = 2
    target[torch.rand(40, generator=g) < 0.2] = 255
    target[sample == 2] = 255
    return logits, target, sample


@pytest.mark.parametrize("seed", [0, 1])
def test_per_sample_losses_match_the_per_sample_loop(seed):
    """The batched per-sample losses against the slow form: the scalar loss on each sample's rows (mask)."""
    from hybridocc.losses import ce_loss_per_sample, geo_scal_loss_per_sample, per_sample_mean, sem_scal_loss_per_sample

    logits, target, sample = _batch_case(seed)
    w = torch.tensor([0.3, 1.0, 2.0, 0.5, 1.5])
    cases = [(ce_loss_per_sample, ce_loss, {}), (ce_loss_per_sample, ce_loss, {"class_weights": w}),
             (geo_scal_loss_per_sample, geo_scal_loss, {}), (sem_scal_loss_per_sample, sem_scal_loss, {})]
    for batched, scalar, kw in cases:
        got = batched(logits, target, sample, 3, **kw)
        loop = torch.stack([scalar(logits[sample == b], target[sample == b], **kw) for b in range(3)])
        torch.testing.assert_close(got, loop, rtol=1e-5, atol=1e-6)
        assert got[2].item() == 0.0  # no supervised voxel in sample 2
        (g_b,) = torch.autograd.grad(got.mean(), logits)
        (g_l,) = torch.autograd.grad(per_sample_mean(lambda x, t: scalar(x, t, **kw), sample, 3, logits, target), logits)
        torch.testing.assert_close(g_b, g_l, rtol=1e-5, atol=1e-7)


def test_group_sum_is_the_sum_of_each_samples_rows():
    from hybridocc.losses import group_sum

    values = torch.arange(24, dtype=torch.float32).view(6, 2, 2)
    sample = torch.tensor([2, 0, 2, 1, 0, 2])
    got = group_sum(values, sample, 4)
    expect = torch.stack([values[sample == b].sum(0) for b in range(4)])
    assert torch.equal(got, expect) and got[3].abs().sum() == 0
    assert torch.equal(group_sum(values, None, 1), values.sum(0, keepdim=True))
    with pytest.raises(ValueError, match="sample"):
        group_sum(values, sample[:5], 4)


def test_label_range_is_checked_with_the_debug_checks_on():
    from hybridocc.losses import ce_loss_per_sample
    from hybridocc.ops import debug

    logits, bad = torch.randn(3, 4), torch.tensor([0, 7, 255])
    with debug.checks():
        for fn in (ce_loss, sem_scal_loss, geo_scal_loss):
            with pytest.raises(ValueError, match="label 7"):
                fn(logits, bad)
    with debug.checks(False):  # off: no host read of the labels; torch's own index check still refuses
        with pytest.raises((IndexError, RuntimeError)):
            ce_loss(logits, bad)
        with pytest.raises(ValueError, match="sample"):
            ce_loss_per_sample(logits, torch.tensor([0, 1, 255]), torch.zeros(2, dtype=torch.long), 1)
