"""Batch norm folded into the preceding convolution while it uses running statistics.

A BatchNorm2d in eval mode (``model.eval()``, or ``norm_eval`` / a frozen stage in training) is the affine map
``y = (z - mean) * s + beta`` with ``s = gamma / sqrt(var + eps)``; applied to a conv's output ``z = W * x + b``
it equals the conv with ``W' = W * s`` (per output channel) and ``b' = (b - mean) * s + beta``. The folded
conv skips one full read and write of every activation map (on the 2-core CPU the R101's 104 BN layers were
~7 % of its forward at 928x1600, fp32 and bf16).

Nothing about the modules' names or parameters changes (checkpoints load as before): :func:`fold_batchnorms`
links each conv to the BN that directly follows it (an unregistered reference) and turns the BN into
:class:`FoldedBatchNorm2d`, which passes its input through while it is in eval mode, because the conv has then
applied it. In training mode (batch statistics) both modules run as usual. The folded weight is recomputed
at every forward from the live parameters (cheap next to the conv), so loading weights, ``.to()``, autograd
(through ``W' = W * s`` to W and, if trainable, to gamma / beta) and ``train()`` / ``eval()`` switches all
stay correct without cache invalidation.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

_FOLD_KEY = "_hybridocc_folded_bn"


class FoldedBatchNorm2d(nn.BatchNorm2d):
    """A BatchNorm2d whose preceding conv applies it while it uses running statistics (module docstring)."""

    def forward(self, x: Tensor) -> Tensor:
        if _folding(self):
            return x
        return super().forward(x)


def _folding(bn: nn.BatchNorm2d) -> bool:
    """True when ``bn`` normalises with fixed running statistics (and so can live inside the conv)."""
    return not bn.training and bn.track_running_stats and bn.running_mean is not None


def folded_weight_bias(conv: nn.Module) -> tuple[Tensor, Tensor | None]:
    """The (weight, bias) ``conv`` should apply: its own, or with its linked eval-mode BN folded in.

    weight (O, C/groups, kh, kw) in the weight's memory format; bias (O,) or None (only when nothing is folded).
    """
    bn = conv.__dict__.get(_FOLD_KEY)
    weight, bias = conv.weight, conv.bias
    if bn is None or not _folding(bn):
        return weight, bias
    scale = torch.rsqrt(bn.running_var + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight
    shift = -bn.running_mean * scale if bias is None else (bias - bn.running_mean) * scale
    if bn.bias is not None:
        shift = shift + bn.bias
    return weight * scale.to(weight.dtype).reshape(-1, 1, 1, 1), shift.to(weight.dtype)


def _link(conv: nn.Module, bn: nn.Module) -> bool:
    if type(bn) is not nn.BatchNorm2d or getattr(conv, "out_channels", None) != bn.num_features:
        return False
    if _FOLD_KEY in conv.__dict__:
        return False
    conv.__dict__[_FOLD_KEY] = bn  # not a registered submodule: state_dict / parameters() unchanged
    bn.__class__ = FoldedBatchNorm2d
    return True


def _is_timm_resnet_block(mod: nn.Module) -> bool:
    return type(mod).__name__ in ("BasicBlock", "Bottleneck") and type(mod).__module__.startswith("timm.models.resnet")


def fold_batchnorms(body: nn.Module, convs: tuple[type, ...]) -> list[str]:
    """Link every BatchNorm2d that directly follows a conv of a type in ``convs`` (whose forward calls
    :func:`folded_weight_bias`), in place. Pairs found: consecutive children of an ``nn.Sequential`` and, in
    timm's ResNet blocks and stem, ``conv{i}`` -> ``bn{i}`` (their forward applies bn{i} right after conv{i}).
    Returns the names of the linked BN modules (relative to ``body``)."""
    linked = []
    for name, mod in body.named_modules():
        if isinstance(mod, nn.Sequential):
            kids = list(mod.named_children())
            pairs = [(conv, bn_name, bn) for (_, conv), (bn_name, bn) in zip(kids, kids[1:])]
        elif _is_timm_resnet_block(mod) or (mod is body and type(getattr(mod, "conv1", None)) in convs):
            pairs = [(getattr(mod, f"conv{i}"), f"bn{i}", getattr(mod, f"bn{i}")) for i in (1, 2, 3)
                     if hasattr(mod, f"conv{i}") and hasattr(mod, f"bn{i}")]
        else:
            continue
        for conv, bn_name, bn in pairs:
            if type(conv) in convs and _link(conv, bn):
                linked.append(f"{name}.{bn_name}" if name else bn_name)
    return linked


__all__ = ["FoldedBatchNorm2d", "fold_batchnorms", "folded_weight_bias"]
