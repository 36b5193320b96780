"""Pretrained weights from a LOCAL file into an :class:`ImageBackbone` / :class:`FPN` (or any module
holding exactly one of each); nothing is ever downloaded.

Files: ``.safetensors`` (safetensors) or anything else via ``torch.load(weights_only=True)``; either a
raw state_dict or a dict wrapping it under ``"state_dict"`` or ``"model"``; a DDP ``module.`` prefix is
stripped.

Key maps (``key_map``):

- ``"native"``: the checkpoint was saved from this project's modules (names used as they are).
- ``"timm"``: a timm model state_dict (``conv1.weight``, ``layer1.0.conv1.weight``, ``fc.weight`` ...):
  every key goes to ``<backbone>.body.<key>``; classifier keys have no counterpart (unexpected).
- ``"mmdet"``: mmdet/mmdet3d detectors such as FCOS3D's ``r101_dcn_fcos3d_pretrain.pth`` or SurroundOcc:
  ``img_backbone.<k>`` / ``backbone.<k>`` -> ``<backbone>.body.<k>`` (mmdet's ResNet and timm's ResNet use
  the same names: conv1, bn1, layer{i}.{j}.conv{1,2,3}/bn{1,2,3}/downsample.{0,1});
  ``img_neck.lateral_convs.i.conv.<p>`` / ``neck.`` -> ``<fpn>.lateral_convs.i.<p>``;
  ``img_neck.fpn_convs.i.conv.<p>`` -> ``<fpn>.output_convs.i.<p>`` for i < number of FPN inputs, else
  ``<fpn>.extra_convs.{i - inputs}.<p>``. mmdet's lateral/fpn index i counts from its ``start_level``,
  as ours counts from the first input, so the indices carry over.
  DCNv2 layers: ``...conv2.weight`` and ``...conv2.conv_offset.{weight,bias}`` (27 output channels) load
  into the backbone's :class:`~hybridocc.model.backbone.dcn.ModulatedDeformConv2d` when it is built with
  ``dcn_stages`` (FCOS3D: stages 3-4); the pre-mmcv-1.x spelling ``...conv2_offset.*`` is mapped to
  ``conv2.conv_offset.*``. Without DCN in that stage the offsets have no counterpart and are unexpected.
  FCOS3D's R101 is caffe-style: build the backbone with ``style="caffe"`` to put the strides where those
  weights expect them (with ``"pytorch"`` style they load but the stride placement differs).
  Other detector parts (``bbox_head.``, ``pts_bbox_head.`` ...) are unexpected.
- ``"auto"``: ``native`` when at least half the keys exist in the module, else ``mmdet`` when any key
  has an mmdet prefix, else ``timm``.

Tensors whose shape differs from the module's are NOT loaded and are listed in ``mismatched``.
"""

from __future__ import annotations

import pickle
import re
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn

from hybridocc.model.backbone.fpn import FPN

KEY_MAPS = ("auto", "native", "timm", "mmdet")
MMDET_BACKBONE_PREFIXES = ("img_backbone.", "backbone.")
MMDET_NECK_PREFIXES = ("img_neck.", "neck.")
_NECK_KEY = re.compile(r"^(lateral_convs|fpn_convs)\.(\d+)\.conv\.(weight|bias)$")
_LEGACY_DCN_OFFSET = re.compile(r"^(.*\.conv2)_offset\.(weight|bias)$")


class CheckpointError(ValueError):
    """A weights file that cannot be read or mapped (named in the message)."""


@dataclass(frozen=True)
class ShapeMismatch:
    key: str
    """Checkpoint key."""
    target: str
    """Module state_dict key it maps to."""
    checkpoint_shape: tuple[int, ...]
    model_shape: tuple[int, ...]


@dataclass
class LoadReport:
    """What :func:`load_pretrained` did.

    missing: module state_dict keys that received nothing (BN ``num_batches_tracked`` counters and the
        targets of ``mismatched`` are not listed). unexpected: checkpoint keys with no counterpart.
    mapped: number of tensors loaded. mismatched: mapped keys whose shapes differ (not loaded).
    loaded: module state_dict keys that were loaded.
    """

    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mapped: int = 0
    mismatched: list[ShapeMismatch] = field(default_factory=list)
    key_map: str = ""
    path: str = ""
    loaded: list[str] = field(default_factory=list)

    def summary(self) -> str:
        """One line: counts, then the loaded / missing / unexpected tensors per top-level name."""
        line = (
            f"loaded {self.mapped} tensors from {Path(self.path).name or '?'} (key_map={self.key_map}): "
            f"{len(self.missing)} missing, {len(self.unexpected)} unexpected, "
            f"{len(self.mismatched)} shape-mismatched"
        )
        parts = []
        for label, keys in (("loaded", self.loaded), ("missing", self.missing), ("unexpected", self.unexpected),
                            ("mismatched", [m.target for m in self.mismatched])):
            groups = count_by_prefix(keys)
            if groups:
                parts.append(f"{label} " + ", ".join(f"{k} {n}" for k, n in groups.items()))
        return line + (f" [{'; '.join(parts)}]" if parts else "")


def count_by_prefix(keys: list[str]) -> dict[str, int]:
    """Number of keys per first dotted component (``backbone``, ``fpn``, ``bbox_head`` ...), in first-seen order."""
    out: dict[str, int] = {}
    for k in keys:
        head = k.split(".", 1)[0]
        out[head] = out.get(head, 0) + 1
    return out


def read_state_dict(path: str | Path, allow_pickle: bool = False) -> dict[str, Tensor]:
    """Read a state_dict (CPU tensors) from a local .pth/.pt/.ckpt or .safetensors file.

    ``allow_pickle=True`` lets ``torch.load`` unpickle arbitrary objects (only for files you trust); by
    default ``weights_only=True`` is used and a file with other objects raises :class:`CheckpointError`.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pretrained weights file not found: {str(path)!r}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            obj: object = load_file(str(path), device="cpu")
        except Exception as err:  # safetensors raises its own error types
            raise CheckpointError(f"{str(path)!r} is not a readable .safetensors file: {err}") from err
    else:
        try:
            obj = torch.load(path, map_location="cpu", weights_only=not allow_pickle)
        except pickle.UnpicklingError as err:
            from hybridocc.fileio import weights_only_reason

            raise CheckpointError(
                f"{str(path)!r} holds objects other than tensors and the tensors-only loader refused it "
                f"({weights_only_reason(str(err))}); re-save only its state_dict (torch.save(model.state_dict()))"
            ) from None
        except (RuntimeError, EOFError, OSError) as err:
            raise CheckpointError(f"{str(path)!r} is not a readable torch checkpoint: {err}") from err
    return _unwrap(obj, path)


def _unwrap(obj: object, path: Path) -> dict[str, Tensor]:
    if isinstance(obj, dict):
        for wrapper in ("state_dict", "model"):
            if isinstance(obj.get(wrapper), dict):
                obj = obj[wrapper]
                break
    if not isinstance(obj, dict) or not obj:
        raise CheckpointError(
            f"{str(path)!r}: expected a state_dict (mapping of names to tensors) or a dict with 'state_dict' "
            f"or 'model', got {type(obj).__name__}{'' if obj else ' (empty)'}"
        )
    bad = [k for k, v in obj.items() if not isinstance(k, str) or not isinstance(v, Tensor)]
    if bad:
        raise CheckpointError(
            f"{str(path)!r}: state_dict entries must map str names to tensors; offending keys: {bad[:5]}"
        )
    if all(k.startswith("module.") for k in obj):
        obj = {k[len("module."):]: v for k, v in obj.items()}
    return dict(obj)


IMAGE_BACKBONE = "ImageBackbone"
"""The ``pretrained_role`` of :class:`~hybridocc.model.backbone.backbone.ImageBackbone`: this module finds the
backbone by that class attribute, so that it does not import backbone.py (which imports this module)."""


def _find_unique(module: nn.Module, cls: type | str) -> str | None:
    """Prefix ('' or 'a.b.') of the only ``cls`` instance inside ``module`` (a class, or a ``pretrained_role``
    name); None when there is none."""
    if isinstance(cls, str):
        role, label = cls, cls
        hits = [name for name, m in module.named_modules() if getattr(type(m), "pretrained_role", None) == role]
    else:
        label = cls.__name__
        hits = [name for name, m in module.named_modules() if isinstance(m, cls)]
    if len(hits) > 1:
        raise CheckpointError(f"load_pretrained: {len(hits)} {label} modules found ({hits}); pass one of them")
    if not hits:
        return None
    return f"{hits[0]}." if hits[0] else ""


def _map_mmdet_neck(rest: str, fpn_prefix: str, num_inputs: int) -> str | None:
    match = _NECK_KEY.match(rest)
    if match is None:
        return None
    kind, idx, param = match.group(1), int(match.group(2)), match.group(3)
    if kind == "lateral_convs":
        return f"{fpn_prefix}lateral_convs.{idx}.{param}"
    if idx < num_inputs:
        return f"{fpn_prefix}output_convs.{idx}.{param}"
    return f"{fpn_prefix}extra_convs.{idx - num_inputs}.{param}"


def map_key(key: str, key_map: str, backbone_prefix: str | None, fpn_prefix: str | None, fpn_inputs: int) -> str | None:
    """Module state_dict name for checkpoint ``key`` under ``key_map`` (not 'auto'), or None.

    backbone_prefix / fpn_prefix: where the ImageBackbone / FPN sit in the module ('' = the module
    itself, None = absent); fpn_inputs: the FPN's number of inputs.
    """
    if key_map == "native":
        return key
    if key_map == "timm":
        return None if backbone_prefix is None else f"{backbone_prefix}body.{key}"
    if key_map != "mmdet":
        raise ValueError(f"key_map must be one of {KEY_MAPS}, got {key_map!r}")
    for prefix in MMDET_BACKBONE_PREFIXES:
        if key.startswith(prefix):
            rest = key[len(prefix):]
            legacy = _LEGACY_DCN_OFFSET.match(rest)
            if legacy is not None:
                rest = f"{legacy.group(1)}.conv_offset.{legacy.group(2)}"
            return None if backbone_prefix is None else f"{backbone_prefix}body.{rest}"
    for prefix in MMDET_NECK_PREFIXES:
        if key.startswith(prefix):
            return None if fpn_prefix is None else _map_mmdet_neck(key[len(prefix):], fpn_prefix, fpn_inputs)
    return None


def _resolve_auto(keys: list[str], target_keys: set[str]) -> str:
    if sum(k in target_keys for k in keys) * 2 >= len(keys):
        return "native"
    if any(k.startswith(MMDET_BACKBONE_PREFIXES + MMDET_NECK_PREFIXES) for k in keys):
        return "mmdet"
    return "timm"


def load_pretrained(
    module: nn.Module, path: str | Path, key_map: str = "auto", allow_pickle: bool = False
) -> LoadReport:
    """Load local weights into ``module`` (an ImageBackbone, FPN, BackboneFPN or a model holding them).

    Prints nothing; returns a :class:`LoadReport`. Raises FileNotFoundError for a missing file and
    CheckpointError for an unreadable one or two checkpoint keys mapping onto the same tensor.
    """
    if key_map not in KEY_MAPS:
        raise ValueError(f"key_map must be one of {KEY_MAPS}, got {key_map!r}")
    state = read_state_dict(path, allow_pickle=allow_pickle)
    target = module.state_dict()
    resolved = _resolve_auto(list(state), set(target)) if key_map == "auto" else key_map
    backbone_prefix = _find_unique(module, IMAGE_BACKBONE)
    fpn_prefix = _find_unique(module, FPN)
    fpn_inputs = 0 if fpn_prefix is None else len(module.get_submodule(fpn_prefix.rstrip(".")).in_channels)

    report = LoadReport(key_map=resolved, path=str(path))
    to_load: dict[str, Tensor] = {}
    source: dict[str, str] = {}
    mismatched_targets: set[str] = set()
    for key, tensor in state.items():
        name = map_key(key, resolved, backbone_prefix, fpn_prefix, fpn_inputs)
        if name is None or name not in target:
            report.unexpected.append(key)
            continue
        if name in source:
            raise CheckpointError(f"{str(path)!r}: keys {source[name]!r} and {key!r} both map to {name!r}")
        source[name] = key
        if tuple(tensor.shape) != tuple(target[name].shape):
            report.mismatched.append(ShapeMismatch(key, name, tuple(tensor.shape), tuple(target[name].shape)))
            mismatched_targets.add(name)
            continue
        to_load[name] = tensor
    result = module.load_state_dict(to_load, strict=False)
    if result.unexpected_keys:  # cannot happen: every name was checked against state_dict()
        raise CheckpointError(f"internal mapping error, unexpected keys {result.unexpected_keys[:5]}")
    report.mapped = len(to_load)
    report.loaded = list(to_load)
    report.missing = [
        k for k in target if k not in to_load and k not in mismatched_targets and not k.endswith("num_batches_tracked")
    ]
    return report


def backbone_problems(module: nn.Module, report: LoadReport) -> tuple[list[str], list[ShapeMismatch]]:
    """(missing, shape-mismatched) entries of ``report`` that belong to the ImageBackbone inside ``module``."""
    prefix = _find_unique(module, IMAGE_BACKBONE)
    if prefix is None:
        return [], []
    missing = [k for k in report.missing if k.startswith(prefix)]
    mismatched = [m for m in report.mismatched if m.target.startswith(prefix)]
    return missing, mismatched


def load_encoder_pretrained(module: nn.Module, path: str | Path, strict: bool = True) -> LoadReport:
    """Load an initialisation checkpoint into an encoder (BackboneFPN, or a module holding one ImageBackbone)
    with :func:`load_pretrained` (``key_map="auto"``), then check the BACKBONE part.

    strict: raise :class:`CheckpointError` when any backbone tensor is missing or shape-mismatched (the
    weights do not fit the backbone as configured: wrong depth, style, ``dcn_stages`` ...). Neck and other
    keys never make it fail: a checkpoint's neck may legitimately differ (SurroundOcc's 512-wide FPN) and
    its detector head is never used. A file from which nothing loads always fails.
    """
    report = load_pretrained(module, path)
    if report.mapped == 0:
        raise CheckpointError(f"pretrained weights {str(path)!r}: no tensor matched the encoder ({report.summary()})")
    missing, mismatched = backbone_problems(module, report)
    if strict and (missing or mismatched):
        shown = ", ".join(missing[:4] + [f"{m.target} {m.checkpoint_shape} vs {m.model_shape}" for m in mismatched[:4]])
        raise CheckpointError(
            f"model.backbone.pretrained={str(path)!r}: {len(missing)} backbone tensors missing and "
            f"{len(mismatched)} shape-mismatched (e.g. {shown}); the file does not fit the configured backbone "
            "(check model.backbone.name / style / dcn_stages), or set model.backbone.strict_load=false to "
            "train with those tensors randomly initialised"
        )
    return report


__all__ = [
    "CheckpointError",
    "KEY_MAPS",
    "LoadReport",
    "ShapeMismatch",
    "backbone_problems",
    "count_by_prefix",
    "load_encoder_pretrained",
    "load_pretrained",
    "map_key",
    "read_state_dict",
]
