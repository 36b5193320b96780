"""Counting host syncs in tests: patch the ``torch.Tensor`` methods that read a value back to the host.

Shared by the host-sync bound of a training step (tests/model/test_host_syncs.py) and the no-sync checks of
single components (NeRF loss, sphere geometry, spherical maps).
"""

from __future__ import annotations

import collections
import contextlib
import os
import sys

import torch

import hybridocc

PACKAGE_DIR = os.path.dirname(os.path.abspath(hybridocc.__file__)) + os.sep
SYNC_METHODS = ("item", "__bool__", "__int__", "__float__", "__index__", "tolist", "cpu", "numpy")


@contextlib.contextmanager
def count_host_syncs(prefix: str = PACKAGE_DIR, methods: tuple[str, ...] = SYNC_METHODS):
    """Patch ``methods`` of torch.Tensor; yields a Counter of 'file:line method' -> calls whose immediate
    caller's file starts with ``prefix`` (file relative to it; "" counts every caller). On exit the
    originals are restored (a method torch.Tensor inherits is deleted again, not shadowed)."""
    counts: collections.Counter = collections.Counter()
    originals = {name: getattr(torch.Tensor, name) for name in methods}
    own = {name: name in vars(torch.Tensor) for name in methods}  # else inherited from torch._C.TensorBase

    def wrap(name, fn):
        def counted(self, *args, **kwargs):
            caller = sys._getframe(1)
            path = caller.f_code.co_filename
            if path.startswith(prefix):
                counts[f"{path[len(prefix):]}:{caller.f_lineno} {name}"] += 1
            return fn(self, *args, **kwargs)
        return counted

    for name, fn in originals.items():
        setattr(torch.Tensor, name, wrap(name, fn))
    try:
        yield counts
    finally:
        for name, fn in originals.items():
            if own[name]:
                setattr(torch.Tensor, name, fn)
            else:
                delattr(torch.Tensor, name)


def kinds(counts: collections.Counter) -> collections.Counter:
    """'file:line method' counts -> method -> calls."""
    out: collections.Counter = collections.Counter()
    for key, n in counts.items():
        out[key.rsplit(" ", 1)[1]] += n
    return out
