"""Every trainable parameter gets a gradient in every training step, whatever the data (ops.graph), and the
probe that tells DDP whether to search for unused parameters leaves no trace (model.diagnostics).

The data-dependent shortcuts (a sparse level without any query, a deformable attention without any visible
(query, camera) pair, the projected-feature head without voxels) keep their parameters in the graph through
an exact zero: the loss and every gradient that existed without it are bit-identical, the parameters the
shortcut skips get zeros. Compared against the same step with the zero terms switched off
(``ops.graph.disabled``), which is the model without them.
"""

from __future__ import annotations

import contextlib
import random

import numpy as np
import pytest
import torch

from hybridocc.model.build import build_criterion, build_model
from hybridocc.model.diagnostics import unused_parameters
from hybridocc.ops import graph
from tests.helpers.tiny import tiny_batch, tiny_config

FAST = ("model.backbone.name=resnet10t",)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


def _bits(t: torch.Tensor) -> torch.Tensor:
    return t.detach().view(torch.int32) if t.dtype == torch.float32 else t.detach()


def _step(cfg, batch, zero_terms: bool = True):
    """One training forward + backward from the same init and RNG -> (model, output, total loss, grads)."""
    torch.manual_seed(0)
    model, crit = build_model(cfg), build_criterion(cfg)
    model.train()
    torch.manual_seed(1)
    with contextlib.nullcontext() if zero_terms else graph.disabled():
        out = model(batch)
        total = crit(out, batch)["total"]
        total.backward()
    grads = {n: p.grad for n, p in model.named_parameters() if p.requires_grad}
    return model, out, total.detach(), grads


def _compare(cfg, batch) -> tuple[list[str], list]:
    """The step with and without the zero terms: same loss and same gradients bit for bit where the latter
    has them; every parameter has one with them; -> (parameters that only the zero terms reach, output)."""
    _, out, loss, grads = _step(cfg, batch)
    _, _, ref_loss, ref_grads = _step(cfg, batch, zero_terms=False)
    assert torch.equal(_bits(loss), _bits(ref_loss))
    assert [n for n, g in grads.items() if g is None] == []
    gained = [n for n, g in ref_grads.items() if g is None]
    for n, g in ref_grads.items():
        if g is not None:
            assert torch.equal(_bits(grads[n]), _bits(g)), n
    for n in gained:
        assert torch.count_nonzero(grads[n]) == 0, n
    return gained, out


def _sizes(out) -> list[int | None]:
    return [None if lv.prediction is None else lv.queries.size for lv in out.levels]


def test_normal_step_is_bit_identical_with_and_without_the_zero_terms():
    gained, out = _compare(tiny_config(*FAST), tiny_batch(2))
    assert all(s > 0 for s in _sizes(out))
    assert gained == []  # no shortcut taken: nothing for the zero terms to add


@pytest.mark.parametrize("nerf", [False, True])
def test_empty_sparse_levels_give_zero_gradients_to_what_they_skip(nerf):
    cfg = tiny_config(*FAST, "model.transformer.threshold=1.0", f"model.nerf.enabled={str(nerf).lower()}")
    gained, out = _compare(cfg, tiny_batch(2))
    assert _sizes(out)[0] > 0 and _sizes(out)[1:] == [0, 0, 0]
    for l in (1, 2, 3):  # each empty level's value projection, camera embeddings, SCA layers, query embeddings
        for part in ("transfer.0.weight", "cams_embed", "layers.0.cross_attn.deform.value_proj.weight",
                     "layers.0.conv.conv1.weight", "pos.0.weight", "up_proj.weight", "empty_parent"):
            assert f"transformer.{l}.{part}" in gained, part
    assert not any(n.startswith("transformer.0.") for n in gained)
    if not nerf:  # the FPN maps that only the empty levels read
        assert any(n.startswith("encoder.fpn.output_convs.") for n in gained)


def _blind(batch):
    """The batch's cameras moved 1 km away from the grid: no voxel in any camera's view (nor in the NeRF
    branch's: no BCE voxel is seen)."""
    v = batch.views
    shift = torch.eye(4)
    shift[2, 3] = 1000.0
    batch.views = type(v)(grid2img=v.grid2img @ shift, grid2cam=v.grid2cam @ shift, cam2img=v.cam2img,
                          image_hw=v.image_hw)
    return batch


@pytest.mark.parametrize("nerf", [False, True])
def test_no_visible_query_gives_zero_gradients_to_the_attention(nerf):
    cfg = tiny_config(*FAST, f"model.nerf.enabled={str(nerf).lower()}")
    gained, out = _compare(cfg, _blind(tiny_batch(1)))
    assert all(s > 0 for s in _sizes(out))
    assert any(n.startswith("transformer.0.layers.0.cross_attn.deform.value_proj") for n in gained)
    assert any(n.startswith("transformer.3.transfer") for n in gained)


def test_no_lidar_ray_and_no_bce_voxel_leave_nothing_unused():
    batch = _blind(tiny_batch(1))
    batch.depth.zero_()
    _, out, _, grads = _step(tiny_config(*FAST, "model.transformer.threshold=1.0"), batch)
    assert out.levels[1].diagnostics.num_rays == 0 and out.levels[1].diagnostics.bce_sigma.numel() == 0
    assert [n for n, g in grads.items() if g is None] == []


def test_no_transformer_ablation_without_voxels_keeps_its_head_in_the_graph():
    cfg = tiny_config(*FAST, "model.transformer.enabled=false", "model.transformer.threshold=1.0")
    _, out, _, grads = _step(cfg, tiny_batch(1))
    assert _sizes(out)[-1] == 0
    assert all(grads[n] is not None and torch.count_nonzero(grads[n]) == 0
               for n in grads if n.startswith("nerf_only_head.transfer"))
    # what the configuration itself leaves unused: the FPN's finest map (level V1), which no part reads
    missing = [n for n, g in grads.items() if g is None]
    assert len(missing) == 2 and all(n.startswith("encoder.fpn.output_convs.") for n in missing)
    torch.manual_seed(0)
    model, crit = build_model(cfg), build_criterion(cfg)
    assert unused_parameters(model, crit, tiny_batch(1)) == missing


# ------------------------------------------------------------------------------------------------- probe
PROBE_CFG = (*FAST, "model.nerf.grad_warmup=5", "model.nerf.oracle=degraded", "model.transformer.dropout=0.1")
"""Probe state to restore: BatchNorm statistics (norm_eval false), the NeRF calibration EMAs and its step
counter (grad_warmup), the degraded oracle's forward counter (a Python int), dropout and ray draws (RNG)."""


def _rng_snapshot():
    return random.getstate(), np.random.get_state()[1].copy(), torch.get_rng_state()


def test_probe_finds_nothing_in_the_hybrid_config_and_leaves_no_trace():
    cfg = tiny_config(*PROBE_CFG)
    torch.manual_seed(0)
    model, crit = build_model(cfg), build_criterion(cfg)
    model.train()
    model.encoder.backbone.eval()  # a submodule in another mode: kept as it is
    before = {k: v.clone() for k, v in model.state_dict().items()}
    modes = [m.training for m in model.modules()]
    first = next(model.parameters())
    first.grad = held = torch.ones_like(first)  # a gradient already there (e.g. mid-accumulation): kept
    calls, rng = model.oracle_calls, _rng_snapshot()
    assert unused_parameters(model, crit, tiny_batch(2)) == []
    after = model.state_dict()
    assert before.keys() == after.keys() and all(torch.equal(_bits(before[k]), _bits(after[k])) for k in before)
    assert model.oracle_calls == calls and [m.training for m in model.modules()] == modes
    now = _rng_snapshot()
    assert now[0] == rng[0] and np.array_equal(now[1], rng[1]) and torch.equal(now[2], rng[2])
    assert first.grad is held and torch.equal(held, torch.ones_like(first))
    assert all(p.grad is None for p in model.parameters() if p is not first)


def _train(cfg, steps: int, probe: bool) -> dict:
    torch.manual_seed(0)
    model, crit = build_model(cfg), build_criterion(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.01)
    model.train()
    torch.manual_seed(7)
    for step in range(steps):
        batch = tiny_batch(1, seed=step)
        if probe and step in (0, 1):
            assert unused_parameters(model, crit, batch) == []
        crit(model(batch), batch)["total"].backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
    return {k: v.clone() for k, v in model.state_dict().items()} | {"oracle_calls": torch.tensor(model.oracle_calls)}


def test_training_with_the_probe_is_bit_identical_to_training_without():
    cfg = tiny_config(*PROBE_CFG)
    plain, probed = _train(cfg, 3, probe=False), _train(cfg, 3, probe=True)
    assert plain.keys() == probed.keys()
    for k in plain:
        assert torch.equal(_bits(plain[k]), _bits(probed[k])), k
    assert int(plain["oracle_calls"]) == 3 and torch.isfinite(plain["branch.occ_fraction"]).all()
