"""Activation checkpointing (runtime.checkpoint_backbone, runtime.checkpoint_transformer) and the bf16 switches
of the builder: same loss and gradients as without checkpointing, switched on where asked."""

from __future__ import annotations

import torch

from hybridocc.model.build import build_criterion, build_encoder, build_model
from hybridocc.model.transformer import TransformerLevel
from tests.helpers.tiny import tiny_batch, tiny_config


def _grads(*extra: str, preset: str = "synthetic"):
    cfg = tiny_config("model.transformer.dropout=0.1", *extra, preset=preset)
    torch.manual_seed(0)
    model = build_model(cfg).train()
    batch = tiny_batch(batch_size=1)
    torch.manual_seed(1)  # dropout masks and NeRF samples: the same draws in both runs
    loss = build_criterion(cfg)(model(batch), batch)["total"]
    loss.backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return model, float(loss.detach()), grads


def _assert_same(a, b):
    (_, loss_a, ga), (_, loss_b, gb) = a, b
    assert loss_a == loss_b
    assert ga.keys() == gb.keys() and len(ga) > 10
    for n in ga:
        torch.testing.assert_close(ga[n], gb[n], rtol=1e-5, atol=1e-7, msg=lambda m: f"{n}: {m}")


def test_checkpointing_gives_the_same_gradients():
    plain = _grads()
    ckpt = _grads("runtime.checkpoint_backbone=true", "runtime.checkpoint_transformer=true")
    model = ckpt[0]
    assert model.encoder.backbone.checkpointed == ["layer1", "layer2", "layer3", "layer4"]
    assert all(m.checkpoint for m in model.modules() if isinstance(m, TransformerLevel))
    assert not any(m.checkpoint for m in plain[0].modules() if isinstance(m, TransformerLevel))
    assert plain[0].encoder.backbone.checkpointed == []
    _assert_same(plain, ckpt)


def test_checkpointing_the_surroundocc_levels_gives_the_same_gradients():
    extra = ("model.surroundocc.embed_dims=[16,16,16]", "model.surroundocc.num_layers=[1,1,1]",
             "model.surroundocc.decoder_dims=[16,16,16,16]", "model.backbone.num_levels=3")
    plain = _grads(*extra, "model.arch=surroundocc", "model.nerf.enabled=false")
    ckpt = _grads(*extra, "model.arch=surroundocc", "model.nerf.enabled=false", "runtime.checkpoint_transformer=true")
    assert sum(m.checkpoint for m in ckpt[0].modules() if isinstance(m, TransformerLevel)) == 3
    _assert_same(plain, ckpt)


def test_checkpointing_is_off_in_eval_and_without_grad():
    cfg = tiny_config("runtime.checkpoint_backbone=true", "runtime.checkpoint_transformer=true")
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    calls = []
    orig = torch.utils.checkpoint.checkpoint
    torch.utils.checkpoint.checkpoint = lambda *a, **k: calls.append(1) or orig(*a, **k)
    try:
        with torch.no_grad():
            model(tiny_batch(batch_size=1))
    finally:
        torch.utils.checkpoint.checkpoint = orig
    assert calls == []


def test_bf16_switches_channels_last_on():
    assert build_encoder(tiny_config()).backbone.channels_last  # the default
    off = "runtime.channels_last=false"
    assert not build_encoder(tiny_config(off)).backbone.channels_last
    assert build_encoder(tiny_config(off, "train.bf16=true")).backbone.channels_last
    assert build_encoder(tiny_config(off, "eval.bf16=true")).backbone.channels_last


def test_cpu_bf16_convs_take_float32_weight_gradients():
    """Under CPU bf16 autocast the backbone's convs give the same forward as plain autocast and weight
    gradients close to the float32 ones (computed in float32 from the bf16 activations)."""
    from torch import nn

    from hybridocc.model.backbone.backbone import fp32_weight_grads_under_cpu_bf16

    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 16, 3, padding=1), nn.ReLU(), nn.Conv2d(16, 8, 3, stride=2, padding=1))
    routed = nn.Sequential(*[m for m in __import__("copy").deepcopy(net)])
    assert fp32_weight_grads_under_cpu_bf16(routed) == 2
    x = torch.randn(2, 3, 20, 24)
    ref = net(x).float()
    ref.square().sum().backward()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        plain = net(x)
        out = routed(x)
    assert out.dtype == torch.bfloat16 and torch.equal(out, plain)  # same bf16 forward
    assert "ConvFp32WeightGrad" in type(out.grad_fn).__name__ and "ConvFp32" not in type(plain.grad_fn).__name__
    out.float().square().sum().backward()
    for a, b in zip(routed.parameters(), net.parameters()):
        torch.testing.assert_close(a.grad, b.grad, rtol=3e-2, atol=3e-2 * float(b.grad.abs().max()))
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(routed(x), net(x))  # no grad: the conv's own forward


def test_switched_backbones_deep_copy_with_their_own_weights():
    """The checkpointed stages and routed convs are subclasses, not closures: a deep copy computes with
    its own weights (no reference to the original module survives)."""
    import copy

    enc = build_encoder(tiny_config("runtime.checkpoint_backbone=true")).train()
    twin = copy.deepcopy(enc)
    with torch.no_grad():
        for p in twin.parameters():
            p.mul_(0.5)
    x = torch.randn(1, 2, 3, 64, 96)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        a, b = enc(x)[-1], twin(x)[-1]
    assert not torch.equal(a, b)


def test_backbone_checkpointing_recomputes_one_block_at_a_time():
    """Each residual block of a checkpointed stage is its own checkpoint (the recompute peak is one
    block's activations, not a whole stage's), in training with gradients only."""
    enc = build_encoder(tiny_config("runtime.checkpoint_backbone=true")).train()
    body = enc.backbone.body
    stage_blocks = [block for name in enc.backbone.checkpointed for block in body.get_submodule(name)]
    assert len(stage_blocks) > len(enc.backbone.checkpointed)  # the tiny ResNet's stages hold several blocks
    calls = []
    orig = torch.utils.checkpoint.checkpoint
    torch.utils.checkpoint.checkpoint = lambda fn, *a, **k: calls.append(fn) or orig(fn, *a, **k)
    try:
        enc(torch.randn(1, 2, 3, 64, 96))[-1].sum().backward()
    finally:
        torch.utils.checkpoint.checkpoint = orig
    assert [id(f) for f in calls] == [id(m) for m in stage_blocks]
