"""AdamW state restored from a checkpoint keeps the running optimizer's kernel (fused AdamW)."""

from __future__ import annotations

import torch

from hybridocc.engine.trainer import load_optimizer_state


def _params():
    torch.manual_seed(0)
    return [torch.nn.Parameter(torch.randn(5, 3)), torch.nn.Parameter(torch.randn(7))]


def _step(opt, params):
    loss = sum((p ** 2).sum() for p in params)
    loss.backward()
    opt.step()
    opt.zero_grad(set_to_none=True)


def test_a_checkpoint_of_the_per_tensor_adamw_resumes_fused_with_its_state():
    old_params = _params()
    old = torch.optim.AdamW([{"params": old_params[:1], "lr": 1e-3}, {"params": old_params[1:], "lr": 2e-3}],
                            weight_decay=0.01)  # fused=None: the loop kernel, as checkpoints before the switch
    for _ in range(2):
        _step(old, old_params)
    saved = old.state_dict()
    assert [g["fused"] for g in saved["param_groups"]] == [None, None]

    new_params = [torch.nn.Parameter(p.detach().clone()) for p in old_params]
    new = torch.optim.AdamW([{"params": new_params[:1], "lr": 5.0}, {"params": new_params[1:], "lr": 5.0}],
                            weight_decay=0.01, fused=True)
    load_optimizer_state(new, saved)
    assert [g["fused"] for g in new.param_groups] == [True, True]  # the running kernel stays
    assert [g["lr"] for g in new.param_groups] == [1e-3, 2e-3]  # hyper-parameters from the checkpoint
    for p_old, p_new in zip(old_params, new_params):
        torch.testing.assert_close(new.state[p_new]["exp_avg"], old.state[p_old]["exp_avg"])
        assert float(new.state[p_new]["step"]) == 2.0
    # the next step is the same update (fused vs loop kernel: float rounding)
    _step(old, old_params)
    _step(new, new_params)
    for p_old, p_new in zip(old_params, new_params):
        torch.testing.assert_close(p_new, p_old, rtol=1e-5, atol=1e-6)
