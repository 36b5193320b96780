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
        raise ValueError("branch_gradient_ratio: the model gave no implicit branch loss (model.nerf.enabled=false?)")
    g_exp = _grad_norm(l_exp, params)
    g_imp = _grad_norm(criterion.beta * l_imp, params)
    return {"ratio": g_imp / max(g_exp, 1e-30), "grad_imp": g_imp, "grad_exp": g_exp,
            "loss_imp": float(l_imp.detach()), "loss_exp": float(l_exp.detach())}
