"""The debug switch of the value checks inside the hot path.

Checks of tensor *values* (index ranges, label ranges, duplicate sites) need the value on the host: on a GPU
each one is a device -> host sync that stalls the queue. Inputs are validated once where they enter (the
datasets check labels, :class:`~hybridocc.ops.sparse_conv.SparseVoxels` built by a user checks its sites);
the checks that would repeat inside every layer, loss term and scatter run only when this switch is on.
Shape, dtype and device checks (host metadata, free) always run.

On: environment variable ``HYBRIDOCC_DEBUG=1`` (read at import), :func:`set_checks`, or the context manager
:func:`checks`. Off, a bad value inside is caught by torch itself (an index error on CPU, a device-side
assert on CUDA) instead of a ValueError naming the field.
"""

from __future__ import annotations

import contextlib
import os

_FALSE = ("", "0", "false", "no", "off")

_enabled = os.environ.get("HYBRIDOCC_DEBUG", "").strip().lower() not in _FALSE


def checks_enabled() -> bool:
    """True when the value checks inside the hot path run (``HYBRIDOCC_DEBUG=1`` or :func:`set_checks`)."""
    return _enabled


def set_checks(enabled: bool) -> bool:
    """Switch the inside value checks on or off for this process; returns the previous setting."""
    global _enabled
    if not isinstance(enabled, bool):
        raise ValueError(f"set_checks: enabled must be a bool, got {type(enabled).__name__}")
    previous, _enabled = _enabled, enabled
    return previous


@contextlib.contextmanager
def checks(enabled: bool = True):
    """``with checks():`` runs its body with the inside value checks on (restored after)."""
    previous = set_checks(enabled)
    try:
        yield
    finally:
        set_checks(previous)
