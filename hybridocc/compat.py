"""Environment shims, each guarded so that it is a no-op where the environment is normal.

1. torchvision: the PyPI wheel paired with the CPU torch wheel here is a CUDA build whose compiled
   extension cannot load (it links ``libc10_cuda.so``). ``import torchvision`` then fails inside its
   meta registrations with ``operator torchvision::nms does not exist``. If (and only if) loading the
   extension fails, we declare the two operator schemas those registrations need. Compiled ops
   (``roi_align``, ``deform_conv2d``, ``ops.nms``) stay unavailable; hybridocc does not use them.
   Declaring them when the extension DID load would abort with a duplicate registration, hence the guard.
2. spconv (CPU wheel): its backward calls ``torch.cuda.current_stream()`` unconditionally. When CUDA is
   unavailable we replace ``get_current_stream`` in the three spconv modules that bound it by name with
   a function returning the null stream (0). With CUDA present nothing is touched.

Call :func:`import_torchvision` / :func:`import_spconv` instead of importing those packages directly.
"""

from __future__ import annotations

import glob
import importlib.util
import os
from types import ModuleType

import torch

_TV_STATE: dict[str, object] = {}
_SPCONV_STATE: dict[str, object] = {}


def _torchvision_extension_paths() -> list[str]:
    spec = importlib.util.find_spec("torchvision")
    if spec is None or not spec.submodule_search_locations:
        return []
    root = list(spec.submodule_search_locations)[0]
    return sorted(glob.glob(os.path.join(root, "_C*.so")) + glob.glob(os.path.join(root, "_C*.pyd")))


def ensure_torchvision_ops(extension_paths: list[str] | None = None) -> str:
    """Make ``import torchvision`` work; return which path was taken.

    Returns ``"native"`` when the compiled extension loads (nothing else done), ``"shim"`` when the
    schemas had to be declared, ``"absent"`` when torchvision is not installed. Idempotent.
    """
    if "mode" in _TV_STATE:
        return str(_TV_STATE["mode"])
    paths = _torchvision_extension_paths() if extension_paths is None else extension_paths
    if not paths and importlib.util.find_spec("torchvision") is None:
        _TV_STATE["mode"] = "absent"
        return "absent"
    loaded = False
    for path in paths:
        try:
            torch.ops.load_library(path)
            loaded = True
            break
        except OSError:
            continue
    if loaded or _has_op("torchvision", "nms"):
        _TV_STATE["mode"] = "native"
        return "native"
    lib = torch.library.Library("torchvision", "DEF")
    lib.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    lib.define(
        "qnms(Tensor dets, Tensor scores, float iou_threshold, Tensor scale, int zero_point) -> Tensor"
    )
    _TV_STATE["lib"] = lib  # keep the library object alive, or the definitions are dropped
    _TV_STATE["mode"] = "shim"
    return "shim"


def _has_op(namespace: str, name: str) -> bool:
    try:
        getattr(getattr(torch.ops, namespace), name)
        return True
    except (AttributeError, RuntimeError):
        return False


def import_torchvision() -> ModuleType:
    ensure_torchvision_ops()
    import torchvision

    return torchvision


def import_timm() -> ModuleType:
    ensure_torchvision_ops()
    import timm

    return timm


def _null_stream() -> int:
    return 0


def patch_spconv(cuda_available: bool | None = None) -> str:
    """Apply the spconv CPU-backward shim if needed; return ``"patched"``, ``"native"`` or ``"absent"``."""
    if "mode" in _SPCONV_STATE:
        return str(_SPCONV_STATE["mode"])
    if importlib.util.find_spec("spconv") is None:
        _SPCONV_STATE["mode"] = "absent"
        return "absent"
    cuda = torch.cuda.is_available() if cuda_available is None else cuda_available
    if cuda:
        _SPCONV_STATE["mode"] = "native"
        return "native"
    import spconv.pytorch.cppcore as cppcore
    import spconv.pytorch.hash as sphash
    import spconv.pytorch.ops as spops

    for mod in (cppcore, spops, sphash):
        if hasattr(mod, "get_current_stream"):
            mod.get_current_stream = _null_stream
    _SPCONV_STATE["mode"] = "patched"
    return "patched"


def import_spconv() -> ModuleType | None:
    """``spconv.pytorch`` with the shim applied, or ``None`` when spconv is not importable."""
    try:
        mode = patch_spconv()
        if mode == "absent":
            return None
        import spconv.pytorch as spconv_pytorch
    except Exception:  # a broken binary install must not take the project down: use the torch backend
        return None
    return spconv_pytorch
