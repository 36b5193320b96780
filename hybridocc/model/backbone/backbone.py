"""Image backbone wrapping ``timm.create_model(..., features_only=True)``, and the backbone+FPN composite.

Stage freezing (``frozen_stages``, mmdet ResNet semantics: -1 nothing, 0 the stem, k the stem and the
first k stages). The timm module names of each supported family:

- ``resnet`` (resnet*, resnext*, wide_resnet*, ...): stem ``conv1`` + ``bn1``; stages ``layer1`` .. ``layer4``.
- ``efficientnet`` (efficientnet_*, mobilenetv3_*, ...): stem ``conv_stem`` + ``bn1``; stages ``blocks[0]`` ..
  ``blocks[n-1]`` (7 for EfficientNet; stage k = ``blocks[k-1]``).

The family is recognised from the module names the timm feature model has, not from the model name.
A frozen module has ``requires_grad=False`` on all its parameters and stays in eval mode (BN statistics
and dropout fixed) whatever ``train()`` is called with, as mmdet does.

DCNv2 (``dcn_stages``, mmdet's ``stage_with_dcn``): the 3x3 ``conv2`` of every block of the chosen
stages becomes a :class:`~hybridocc.model.backbone.dcn.ModulatedDeformConv2d` (mmcv ``DCNv2`` semantics,
deform_groups 1, zero-initialised ``conv_offset``), with the same geometry and the weights it replaces, so
the ``layer{3,4}.*.conv2.{weight,conv_offset.weight,conv_offset.bias}`` tensors of an mmdet checkpoint
(FCOS3D's ``r101_dcn_fcos3d_pretrain.pth``, SurroundOcc/BEVFormer ``stage_with_dcn=(F, F, T, T)``) load
under the same names. Basic blocks (resnet18/34) get it too (mmdet refuses DCN there).
Caffe-style ResNets (stride on the first 1x1 conv of a bottleneck, as in FCOS3D's R101) are
``style="caffe"``; with ``style="pytorch"`` (timm, stride on the 3x3) such weights still load (identical
names and shapes) but the stride sits on a different conv. Caffe-style weights also expect BGR input
normalised with mean (103.53, 116.28, 123.675) and std 1 (the data pipeline's job, not this module's).
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor, nn

from hybridocc.compat import import_timm
from hybridocc.model.backbone.dcn import ModulatedDeformConv2d
from hybridocc.model.backbone.fold import fold_batchnorms, folded_weight_bias

_FAMILIES: dict[str, tuple[tuple[str, ...], str]] = {
    # family: (stem module names, how the stages are found)
    "resnet": (("conv1", "bn1"), "layers"),
    "efficientnet": (("conv_stem", "bn1"), "blocks"),
}
_STYLES = ("pytorch", "caffe")
TIMM_PRETRAINED = "timm"
"""``pretrained_path`` value that asks timm for its own (ImageNet) weights instead of a local file."""


def detect_family(body: nn.Module) -> str | None:
    """Name of the stage-naming family of a timm feature model (table in the module docstring), or None."""
    children = dict(body.named_children())
    if "conv1" in children and "bn1" in children and "layer1" in children:
        return "resnet"
    if "conv_stem" in children and "bn1" in children and isinstance(children.get("blocks"), nn.Sequential):
        return "efficientnet"
    return None


def stage_module_names(body: nn.Module, family: str) -> tuple[list[str], list[str]]:
    """(stem module names, stage module names in order) of ``body`` for ``family``; only modules present
    (timm's ``features_only`` drops ResNet stages after the last requested output)."""
    stem, kind = _FAMILIES[family]
    children = dict(body.named_children())
    if kind == "layers":
        stages = [f"layer{i}" for i in range(1, 5) if f"layer{i}" in children]
    else:
        stages = [f"blocks.{i}" for i in range(len(children["blocks"]))]
    return list(stem), stages


def frozen_module_names(body: nn.Module, model_name: str, frozen_stages: int) -> list[str]:
    """Names (relative to ``body``) of the modules that ``frozen_stages`` freezes."""
    if frozen_stages < -1:
        raise ValueError(f"frozen_stages must be >= -1, got {frozen_stages}")
    if frozen_stages == -1:
        return []
    family = detect_family(body)
    if family is None:
        names = [n for n, _ in body.named_children()]
        raise ValueError(
            f"frozen_stages={frozen_stages} is not supported for timm model {model_name!r} "
            f"({type(body).__name__} with top-level modules {names}); supported families: {sorted(_FAMILIES)} "
            "(module names conv1/bn1/layer1.. or conv_stem/bn1/blocks); use frozen_stages=-1"
        )
    stem, stages = stage_module_names(body, family)
    if frozen_stages > len(stages):
        raise ValueError(
            f"frozen_stages={frozen_stages} exceeds the {len(stages)} stages present in {model_name!r} "
            f"({stages}); with features_only, stages after the last out_index are not built"
        )
    return stem + stages[:frozen_stages]


def to_caffe_style(body: nn.Module) -> int:
    """Move each strided ResNet bottleneck's stride from its 3x3 conv (``conv2``) to its first 1x1 conv
    (``conv1``), in place. Output sizes are unchanged (1x1/s2 and 3x3/s2/pad1 both give ceil(H/2)).
    Basic blocks (resnet18/34) have no 1x1 conv and are left as they are (mmdet ignores the style there
    too). Returns the number of blocks changed."""
    changed = 0
    for name, block in body.named_modules():
        conv1, conv2 = getattr(block, "conv1", None), getattr(block, "conv2", None)
        if not (isinstance(conv1, nn.Conv2d) and isinstance(conv2, nn.Conv2d) and hasattr(block, "conv3")):
            continue
        if tuple(conv2.stride) == (1, 1):
            continue
        aa = getattr(block, "aa", None)
        if aa is not None and not isinstance(aa, nn.Identity):
            raise ValueError(f"style='caffe' is not supported for anti-aliased bottleneck {name!r}")
        if conv1.kernel_size != (1, 1) or tuple(conv1.stride) != (1, 1):
            raise ValueError(f"style='caffe' expects a 1x1 stride-1 conv1 in bottleneck {name!r}, got {conv1}")
        conv1.stride, conv2.stride = tuple(conv2.stride), (1, 1)
        changed += 1
    return changed


def apply_dcn(body: nn.Module, dcn_stages) -> list[str]:
    """Replace the 3x3 ``conv2`` of every block of the ResNet stages with ``dcn_stages[k - 1]`` true by a
    :class:`ModulatedDeformConv2d` (same geometry and weights, zero offsets), in place. Returns the
    names of the replaced convs. Call it after :func:`to_caffe_style` (it copies the stride it finds)."""
    flags = tuple(bool(f) for f in dcn_stages)
    if len(flags) != 4:
        raise ValueError(f"dcn_stages must give 4 flags (ResNet stages 1..4), got {list(dcn_stages)}")
    if not any(flags):
        return []
    if detect_family(body) != "resnet":
        raise ValueError(f"dcn_stages={list(flags)}: DCN applies to ResNet stages only (use all false for this model)")
    children = dict(body.named_children())
    replaced = []
    for k, on in enumerate(flags, start=1):
        if not on:
            continue
        stage = children.get(f"layer{k}")
        if stage is None:
            raise ValueError(
                f"dcn_stages={list(flags)} asks for DCN in stage {k}, but layer{k} is not built "
                "(features_only drops stages after the last out_index)"
            )
        for idx, block in enumerate(stage):
            conv = getattr(block, "conv2", None)
            if not isinstance(conv, nn.Conv2d) or conv.kernel_size != (3, 3):
                raise ValueError(f"dcn_stages: block layer{k}.{idx} has no 3x3 conv2 to make deformable ({conv})")
            block.conv2 = ModulatedDeformConv2d.from_conv(conv)
            replaced.append(f"layer{k}.{idx}.conv2")
    return replaced


@functools.lru_cache(maxsize=32)
def feature_strides(name: str, out_indices: tuple[int, ...]) -> tuple[int, ...]:
    """Strides of a timm feature model's outputs (fine -> coarse), read without allocating weights."""
    timm = import_timm()
    try:
        with torch.device("meta"):
            body = timm.create_model(name, pretrained=False, features_only=True, out_indices=tuple(out_indices))
    except RuntimeError as err:
        raise ValueError(f"timm cannot build backbone {name!r}: {err}") from err
    except (IndexError, AssertionError) as err:
        raise ValueError(f"out_indices {tuple(out_indices)} are invalid for timm model {name!r}: {err}") from err
    return tuple(int(s) for s in body.feature_info.reduction())


def encoder_max_stride(name: str, out_indices: tuple[int, ...], num_levels: int) -> int:
    """Largest output stride of the backbone + FPN that :func:`hybridocc.model.build.build_encoder` makes:
    the backbone's coarsest stride times 2 per extra FPN level (``max(num_levels, len(out_indices))``
    outputs). Padding the input to a multiple of it makes every level's map cover exactly the input
    (H_l * stride_l == H for all l), so a normalised image coordinate lands on the same spot of every map."""
    strides = feature_strides(name, tuple(int(i) for i in out_indices))
    extra = max(int(num_levels), len(strides)) - len(strides)
    return int(strides[-1]) * 2**extra


def checkpoint_stages(body: nn.Module, model_name: str) -> list[str]:
    """Activation checkpointing of every stage of ``body`` (in place, state_dict keys unchanged): a stage
    in training mode with gradients enabled keeps only its blocks' inputs and recomputes each block's
    activations in backward (``torch.utils.checkpoint``, non-reentrant, RNG state preserved). Returns the stage names."""
    family = detect_family(body)
    if family is None:
        raise ValueError(f"runtime.checkpoint_backbone: stages of timm model {model_name!r} are not known "
                         f"(supported families: {sorted(_FAMILIES)}); use runtime.checkpoint_backbone=false")
    _, stages = stage_module_names(body, family)
    for name in stages:
        stage = body.get_submodule(name)
        if type(stage) is not nn.Sequential:
            raise ValueError(f"runtime.checkpoint_backbone: stage {name!r} of {model_name!r} is a "
                             f"{type(stage).__name__}, not an nn.Sequential; use runtime.checkpoint_backbone=false")
        stage.__class__ = _CheckpointedSequential  # same modules and state_dict, another forward
    return stages


class _CheckpointedSequential(nn.Sequential):
    """An nn.Sequential stage whose activations are recomputed in backward when training with gradients,
    one block (residual unit) at a time: the stage keeps each block's input, and backward recomputes one
    block's activations at once, never the whole stage's. Checkpointing the stage as one piece recomputes
    all its blocks together (ResNet-101's stage 3 has 23): at paper scale (6 x 960x1600, fp32) that
    training step passes 21.8 GiB, one block at a time it peaks at 18.4 GiB (measured)."""

    def forward(self, x: Tensor) -> Tensor:
        if self.training and torch.is_grad_enabled():
            from torch.utils.checkpoint import checkpoint

            for block in self:
                x = checkpoint(block, x, use_reentrant=False)
            return x
        return super().forward(x)


class _ConvFp32WeightGrad(torch.autograd.Function):
    """conv2d of bf16 x, weight, bias: forward and input gradient in bf16, weight / bias gradients computed
    in float32 (from the bf16 saved input and the upcast output gradient) and returned in bf16. On CPUs
    torch's bf16 weight gradient is ~4.5x slower than the fp32 one (and its input gradient ~4x faster)."""

    @staticmethod
    def forward(ctx, x, weight, bias, stride, padding, dilation, groups):
        ctx.save_for_backward(x, weight)
        ctx.conf = (stride, padding, dilation, groups, bias is not None)
        return torch.nn.functional.conv2d(x, weight, bias, stride, padding, dilation, groups)

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        stride, padding, dilation, groups, has_bias = ctx.conf
        conv_bwd = torch.ops.aten.convolution_backward
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            gx = conv_bwd(grad, x, weight, None, stride, padding, dilation, False, [0, 0], groups,
                          [True, False, False])[0]
        if ctx.needs_input_grad[1] or (has_bias and ctx.needs_input_grad[2]):
            _, gw, gb = conv_bwd(grad.float(), x.float(), weight.float(), [weight.shape[0]] if has_bias else None,
                                 stride, padding, dilation, False, [0, 0], groups, [False, True, has_bias])
            gw, gb = gw.to(weight.dtype), None if gb is None else gb.to(weight.dtype)
        return gx, gw, gb, None, None, None, None


def fp32_weight_grads_under_cpu_bf16(module: nn.Module) -> int:
    """Route every plain ``nn.Conv2d`` of ``module`` (zero padding, numeric padding) through
    ``_ConvFp32WeightGrad`` while CPU bf16 autocast is on with gradients and a trainable weight (training
    under ``train.bf16``); anything else runs the usual conv forward. Forward values are unchanged.
    In place (the modules become ``_RoutedConv2d``), state_dict unchanged. Returns the number routed."""
    count = 0
    for conv in module.modules():
        if type(conv) is not nn.Conv2d or conv.padding_mode != "zeros" or isinstance(conv.padding, str):
            continue
        conv.__class__ = _RoutedConv2d
        count += 1
    return count


class _RoutedConv2d(nn.Conv2d):
    """nn.Conv2d taking float32 weight gradients under CPU bf16 autocast (``fp32_weight_grads_under_cpu_bf16``)
    and applying the eval-mode BatchNorm linked to it by ``fold.fold_batchnorms``."""

    def forward(self, x: Tensor) -> Tensor:
        if (x.device.type == "cpu" and torch.is_autocast_enabled("cpu") and torch.is_grad_enabled()
                and torch.get_autocast_dtype("cpu") == torch.bfloat16 and self.weight.requires_grad):
            bf = torch.bfloat16
            weight, bias = folded_weight_bias(self)
            bias = None if bias is None else bias.to(bf)
            return _ConvFp32WeightGrad.apply(x.to(bf), weight.to(bf), bias, self.stride, self.padding,
                                             self.dilation, self.groups)
        return self._conv_forward(x, *folded_weight_bias(self))


def _batchnorms(module: nn.Module) -> list[nn.Module]:
    return [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]


# ``stem`` choices -> timm ResNet ``stem_type`` ("model": the model's own, nothing passed).
_STEMS = {"model": None, "plain": "", "deep": "deep", "deep_tiered": "deep_tiered"}


def _meta_timm_model(name: str, **kwargs) -> nn.Module | None:
    """timm's whole model ``name`` built on the meta device (no weights allocated); None if timm has no such name."""
    timm = import_timm()
    if not timm.is_model(name):
        return None
    with torch.device("meta"):
        return timm.create_model(name, pretrained=False, **kwargs)


def _stem_shapes(body: nn.Module) -> dict[str, tuple[int, ...]]:
    """Parameter shapes of a timm ResNet's stem (``conv1`` / ``bn1``)."""
    return {n: tuple(p.shape) for n, p in body.named_parameters() if n.split(".")[0] in ("conv1", "bn1")}


class ImageBackbone(nn.Module):
    """A timm feature extractor (``pretrained=False``; weights only from a local file).

    name: timm model name ('resnet18', 'resnet50', 'resnet101', 'efficientnet_b7', ...).
    out_indices: timm feature indices (ResNet: 1..4 = layer1..layer4 = strides 4..32).
    frozen_stages: -1 none, 0 stem, k stem + first k stages (module docstring table).
    norm_eval: every BatchNorm stays in eval mode (running stats fixed) and its affine parameters get
        ``requires_grad=False`` (SurroundOcc freezes all BN: ``requires_grad=False`` + ``norm_eval=True``).
    pretrained_path: local .pth/.pt/.safetensors loaded with ``load_pretrained(..., key_map="auto")``;
        the report is kept in ``self.load_report``. A file from which no tensor maps is an error.
        ``"timm"``: timm's own pretrained weights (``timm.create_model(pretrained=True)``; needs timm's
        hub to be reachable or cached); DCN ``conv_offset`` layers stay zero-initialised.
    style: "pytorch" (timm) or "caffe" (stride on the bottleneck's first 1x1 conv; ResNet family only).
    dcn_stages: 4 flags, DCNv2 in the 3x3 convs of ResNet stages 1..4 (module docstring).
    channels_last: run the backbone in ``torch.channels_last`` memory format (faster convolutions under
        bf16 autocast on recent hardware); outputs are returned contiguous. Under autocast the input goes
        channels_last in any case (bf16 convolutions on a contiguous input are slower than fp32 on CPU).
    checkpoint: activation checkpointing of the stages in training (``checkpoint_stages``).
    stem: a timm ResNet's stem: "model" (its own), "plain" (7x7/2 conv to 64 channels), "deep" or
        "deep_tiered" (three 3x3 convs; timm's ``stem_type``). Strides and channels of the outputs are the same.
    fold_bn: apply each BatchNorm inside the conv before it while the BN uses running statistics (eval, or
        ``norm_eval`` / frozen stages in training; ``fold.py``). Same values, one pass over each map fewer.

    ``channels`` / ``strides``: per output, read from timm's ``feature_info``, fine -> coarse.
    forward(images (B*N, 3, H, W)) -> list of (B*N, channels[i], ~H/strides[i], ~W/strides[i]).
    """

    pretrained_role = "ImageBackbone"
    """How ``hybridocc.model.backbone.checkpoint`` recognises this module (its ``IMAGE_BACKBONE``) without
    importing this file."""

    def __init__(
        self,
        name: str,
        out_indices: tuple[int, ...],
        frozen_stages: int = -1,
        norm_eval: bool = False,
        pretrained_path: str | None = None,
        style: str = "pytorch",
        dcn_stages=(False, False, False, False),
        channels_last: bool = False,
        checkpoint: bool = False,
        fold_bn: bool = True,
        stem: str = "model",
    ) -> None:
        super().__init__()
        if style not in _STYLES:
            raise ValueError(f"style must be one of {_STYLES}, got {style!r}")
        out_indices = tuple(int(i) for i in out_indices)
        if not out_indices:
            raise ValueError("out_indices must name at least one feature level")
        if stem not in _STEMS:
            raise ValueError(f"stem must be one of {sorted(_STEMS)}, got {stem!r}")
        timm = import_timm()
        from_timm = pretrained_path == TIMM_PRETRAINED
        stem_args = {} if stem == "model" else {"stem_type": _STEMS[stem]}
        if stem_args:
            from timm.models.resnet import ResNet

            own = _meta_timm_model(name)  # its class takes ``stem_type``; its stem is the one timm's weights have
            if own is not None:  # an unknown name gets create_model's error below
                if not isinstance(own, ResNet):
                    raise ValueError(f"stem={stem!r} applies to timm ResNets (resnet*, resnext*, ...), not {name!r}; "
                                     "use stem=model")
                if from_timm and _stem_shapes(_meta_timm_model(name, **stem_args)) != _stem_shapes(own):
                    raise ValueError(f"stem={stem!r} with pretrained='timm': timm's weights for {name!r} have the "
                                     "model's own stem, another shape; use stem=model")
        try:
            body = timm.create_model(name, pretrained=from_timm, features_only=True, out_indices=out_indices,
                                     **stem_args)
        except RuntimeError as err:  # timm: "Unknown model (...)"
            raise ValueError(f"timm cannot build backbone {name!r}: {err}") from err
        except (IndexError, AssertionError) as err:
            raise ValueError(f"out_indices {out_indices} are invalid for timm model {name!r}: {err}") from err
        except Exception as err:  # pretrained=True: hub unreachable, no weights for this name, ...
            if not from_timm:
                raise
            raise RuntimeError(
                f"pretrained='timm': timm could not provide pretrained weights for {name!r} "
                f"({type(err).__name__}: {err}); pass a local weights file instead"
            ) from err
        self.name = name
        self.body = body
        self.channels: list[int] = [int(c) for c in body.feature_info.channels()]
        self.strides: list[int] = [int(s) for s in body.feature_info.reduction()]
        self.family = detect_family(body)
        self.style = style
        if style == "caffe":
            if self.family != "resnet":
                raise ValueError(f"style='caffe' applies to ResNet bottlenecks only, not to {name!r}")
            to_caffe_style(body)
        self.dcn_stages = tuple(bool(f) for f in dcn_stages)
        self.dcn_convs = apply_dcn(body, self.dcn_stages)
        self.channels_last = bool(channels_last)
        if self.channels_last:
            body.to(memory_format=torch.channels_last)
        self.checkpointed = checkpoint_stages(body, name) if checkpoint else []
        fp32_weight_grads_under_cpu_bf16(body)
        self.folded_bns = fold_batchnorms(body, (_RoutedConv2d, ModulatedDeformConv2d)) if fold_bn else []
        self.frozen_stages = int(frozen_stages)
        self.norm_eval = bool(norm_eval)
        self._frozen_names = frozen_module_names(body, name, self.frozen_stages)
        for mod_name in self._frozen_names:
            for p in body.get_submodule(mod_name).parameters():
                p.requires_grad_(False)
        if self.norm_eval:
            for bn in _batchnorms(body):
                for p in bn.parameters():
                    p.requires_grad_(False)
        self.load_report = None
        self.pretrained_source = "timm" if from_timm else (pretrained_path or "")
        if pretrained_path is not None and not from_timm:
            from hybridocc.model.backbone.checkpoint import load_pretrained

            self.load_report = load_pretrained(self, pretrained_path, key_map="auto")
            if self.load_report.mapped == 0:
                raise ValueError(
                    f"pretrained_path {pretrained_path!r}: no tensor matched backbone {name!r} "
                    f"({self.load_report.summary()})"
                )
        self.train()

    @property
    def frozen_module_names(self) -> list[str]:
        """Modules (relative to ``self.body``) frozen by ``frozen_stages``."""
        return list(self._frozen_names)

    def train(self, mode: bool = True) -> "ImageBackbone":
        super().train(mode)
        if mode:
            for mod_name in self._frozen_names:
                self.body.get_submodule(mod_name).eval()
            if self.norm_eval:
                for bn in _batchnorms(self.body):
                    bn.eval()
        return self

    def forward(self, images: Tensor) -> list[Tensor]:
        """images (B*N, 3, H, W) -> feature maps fine -> coarse, (B*N, channels[i], H_i, W_i)."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"ImageBackbone expects images (B*N, 3, H, W), got shape {tuple(images.shape)}")
        if self.channels_last or torch.is_autocast_enabled(images.device.type):
            feats = self.body(images.contiguous(memory_format=torch.channels_last))
            return [f.contiguous() for f in feats]
        return list(self.body(images))


class BackboneFPN(nn.Module):
    """Backbone + FPN over all cameras at once.

    forward(images (B, N, 3, H, W)) -> list of L tensors (B, N, C, H_l, W_l), COARSEST FIRST
    (``out_strides`` in the same order). Reshapes are views: no image or feature copies.
    grid_mask: an augmentation applied to the (B*N, 3, H, W) batch before the backbone in training
    (SurroundOcc's ``extract_img_feat``); a module, so ``eval()`` turns it off.
    infer_chunk_mpix: in inference (eval mode, no autograd) the B*N images go through backbone + FPN in
    chunks of at most this many megapixels (at least one image), into preallocated outputs: the same values
    (eval-mode BN treats images independently) with one chunk's intermediate maps alive instead of all
    cameras' (at 6 x 928x1600 the backbone's stride-4 maps are ~0.6 GB each for the batch). Small images
    stay in one batch (per-image calls of the demo's 96x160 are 2.2x slower). 0 = all at once, as in training.
    """

    def __init__(self, backbone: ImageBackbone, fpn: nn.Module, grid_mask: nn.Module | None = None,
                 infer_chunk_mpix: float = 0.0) -> None:
        super().__init__()
        if not float(infer_chunk_mpix) >= 0:
            raise ValueError(f"BackboneFPN: infer_chunk_mpix must be >= 0 (0 = all images at once), "
                             f"got {infer_chunk_mpix}")
        self.infer_chunk_mpix = float(infer_chunk_mpix)
        in_channels = list(getattr(fpn, "in_channels", []))
        in_strides = list(getattr(fpn, "in_strides", []))
        if in_channels != list(backbone.channels) or in_strides != list(backbone.strides):
            raise ValueError(
                f"FPN expects channels {in_channels} / strides {in_strides} but the backbone gives "
                f"channels {backbone.channels} / strides {backbone.strides}"
            )
        self.backbone = backbone
        self.fpn = fpn
        fp32_weight_grads_under_cpu_bf16(fpn)
        self.grid_mask = grid_mask
        self.load_report = None
        """The :class:`~hybridocc.model.backbone.checkpoint.LoadReport` of the initialisation weights, if any."""

    @property
    def out_channels(self) -> int:
        return int(self.fpn.out_channels)

    @property
    def out_strides(self) -> list[int]:
        """Strides of the outputs, coarse -> fine."""
        return list(self.fpn.out_strides)

    def forward(self, images: Tensor) -> list[Tensor]:
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"BackboneFPN expects images (B, N, 3, H, W), got shape {tuple(images.shape)}")
        b, n = images.shape[:2]
        flat = images.flatten(0, 1)
        pixels = images.shape[-2] * images.shape[-1]
        chunk = max(1, int(self.infer_chunk_mpix * 1e6 // pixels)) if self.infer_chunk_mpix else b * n
        if chunk < b * n and not self.training and not torch.is_grad_enabled():
            outs = None
            for i in range(0, b * n, chunk):
                part = self.fpn(self.backbone(flat[i:i + chunk]))
                if outs is None:
                    outs = [p.new_empty((b * n, *p.shape[1:])) for p in part]
                for o, p in zip(outs, part):
                    o[i:i + chunk].copy_(p)
                del part
            return [o.unflatten(0, (b, n)) for o in outs]
        if self.grid_mask is not None:
            flat = self.grid_mask(flat)
        feats = self.backbone(flat)
        outs = self.fpn(feats)
        del feats
        return [o.unflatten(0, (b, n)) for o in outs]


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameter elements of ``module`` (only those with requires_grad if ``trainable_only``)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


__all__ = [
    "BackboneFPN",
    "ImageBackbone",
    "TIMM_PRETRAINED",
    "apply_dcn",
    "count_parameters",
    "detect_family",
    "encoder_max_stride",
    "feature_strides",
    "frozen_module_names",
    "stage_module_names",
    "to_caffe_style",
]
