"""Training diagnostics of the model / criterion seam (no effect on training)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from hybridocc.data.batch import OccBatch


def _grad_norm(loss: Tensor, params: list[nn.Parameter]) -> float:
    grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    sq = sum(float(g.double().square().sum()) for g in grads if g is not None)
    return sq ** 0.5


def branch_gradient_ratio(model: nn.Module, criterion, batch: OccBatch) -> dict[str, float]:
    """How strongly the implicit branch's loss pulls on the image encoder against the explicit one.

    One forward of ``model`` (training mode) on ``batch``; -> {"ratio": ‖∇_enc β L_imp‖ / ‖∇_enc L_exp‖,
    "grad_imp", "grad_exp": the two norms, "loss_imp", "loss_exp": the losses}, gradients taken with
    respect to every parameter of ``model.encoder`` (backbone + FPN). No parameter is changed and no
    ``.grad`` is written. Raises ValueError for a model without an implicit branch loss."""
    params = [p for p in model.encoder.parameters() if p.requires_grad]
    was = model.training
    model.train()
    try:
        output = model(batch)
        _, l_exp, l_imp = criterion.parts(output, batch)
    finally:
        model.train(was)
    if l_imp is None:
        raise ValueError("branch_gradient_ratio: the model gave no implicit branch loss (model.nerf.enabled=false "
                         "or model.implicit.kind=none?)")
    g_exp = _grad_norm(l_exp, params)
    g_imp = _grad_norm(criterion.beta * l_imp, params)
    return {"ratio": g_imp / max(g_exp, 1e-30), "grad_imp": g_imp, "grad_exp": g_exp,
            "loss_imp": float(l_imp.detach()), "loss_exp": float(l_exp.detach())}


def unused_parameters(model: nn.Module, criterion, batch: OccBatch, bf16: bool = False) -> list[str]:
    """Names of the trainable parameters of ``model`` that one training step on ``batch`` (forward in
    training mode, bf16 autocast if asked, ``criterion``'s total, backward) leaves without a gradient.

    Leaves no trace: the python, numpy and torch (CPU and the batch's CUDA device) RNG states, every
    buffer (BatchNorm statistics, the NeRF branch's calibration EMAs and step counter, ...), the modules'
    plain number attributes (e.g. the oracle's forward counter), the training mode and the ``.grad`` of
    every parameter are as before the call, so a training that calls it first goes on bit-identical to one
    that does not. The data-dependent shortcuts of the model keep their parameters in the graph (zero
    gradients, :mod:`hybridocc.ops.graph`), so what this finds is what the configuration leaves unused in
    every step (e.g. an FPN level that no part of the model reads)."""
    import random

    import numpy as np

    params = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    grads = [p.grad for _, p in params]
    modules = list(model.modules())
    buffers = [(m, dict(m._buffers)) for m in modules]  # every slot, None ones included, as it is now
    saved = {id(b): b.clone() for _, slots in buffers for b in slots.values() if b is not None}
    numbers = [(m, k, v) for m in modules for k, v in vars(m).items()
               if isinstance(v, (bool, int, float)) and not k.startswith("__")]
    was_training = model.training
    py_state, np_state = random.getstate(), np.random.get_state()
    device = batch.images.device
    devices = [device] if device.type == "cuda" else []
    try:
        with torch.random.fork_rng(devices=devices):
            for _, p in params:
                p.grad = None
            model.train()
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                output = model(batch)
            loss = criterion(output, batch)["total"].float()
            loss.backward()
            missing = [n for n, p in params if p.grad is None]
    finally:
        random.setstate(py_state)
        np.random.set_state(np_state)
        model.train(was_training)
        with torch.no_grad():  # the same tensors (updated in place or replaced) with their old values
            for m, slots in buffers:
                for b in slots.values():
                    if b is not None:
                        b.copy_(saved[id(b)])
                m._buffers.clear()
                m._buffers.update(slots)
        for m, k, v in numbers:
            setattr(m, k, v)
        for (_, p), g in zip(params, grads):
            p.grad = g
    return missing
