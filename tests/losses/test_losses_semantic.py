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
