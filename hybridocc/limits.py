"""Bounds on what the loaders accept, and short reprs of user data for one-line errors.

A small YAML or pickle file can describe a huge structure through shared references (YAML anchors, the
pickle memo): ten lists of ten references to the previous list expand to 10**10 elements when walked,
printed or converted. :func:`structure_problem` measures the expanded size and the nesting depth without
expanding (each shared container is measured once), so a loader refuses such a file in milliseconds.
:func:`short_repr` prints at most a few levels and items of a value, whatever its size.

This module imports only the standard library: anything in the package may use it.
"""

from __future__ import annotations

import reprlib
from typing import Any

CONFIG_MAX_BYTES = 1 << 20
"""Largest YAML config file read (a resolved config is a few KiB)."""
CONFIG_MAX_DEPTH = 16
"""Deepest nesting of containers in a config (a resolved config nests 4 levels)."""
CONFIG_MAX_ITEMS = 100_000
"""Most values (containers and leaves, shared references counted each time) in a config."""
DATA_MAX_DEPTH = 64
"""Deepest nesting of containers in an infos pkl or a checkpoint."""
DATA_SHARED_RATIO = 10
"""An infos pkl or checkpoint may expand to at most this many times its distinct values (plus
:data:`DATA_SHARED_SLACK`) through shared references; files written by the usual tools expand 1:1."""
DATA_SHARED_SLACK = 1_000_000

_REPR = reprlib.Repr()
_REPR.maxlevel = 3
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = _REPR.maxfrozenset = 6
_REPR.maxstring = 60
_REPR.maxother = 60
_REPR.maxlong = 40


def short_repr(value: Any, limit: int = 100) -> str:
    """``repr(value)`` shortened to at most ``limit`` characters (nested containers and long strings cut
    with '...'); never builds the full repr of a large or deeply shared structure."""
    try:
        text = _REPR.repr(value)
    except Exception:  # a repr that raises
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: max(limit - 3, 1)] + "..."


_CONTAINERS = (dict, list, tuple, set, frozenset)


def _children(obj: Any) -> tuple | list | None:
    """The values held by a container (dict keys and values, list / tuple / set items, object ndarray
    items), or None for a leaf."""
    if isinstance(obj, dict):
        return [*obj.keys(), *obj.values()]
    if isinstance(obj, _CONTAINERS):
        return obj
    dtype = getattr(obj, "dtype", None)
    if dtype is not None and getattr(dtype, "hasobject", False) and hasattr(obj, "ravel"):
        return list(obj.ravel())
    return None


_LEAVES = frozenset({str, int, float, bool, bytes, type(None), complex})


class _TooBig(Exception):
    pass


def structure_problem(obj: Any, max_depth: int, max_items: int | None = None,
                      shared_ratio: float | None = None, shared_slack: int = 0) -> str:
    """'' if ``obj`` is within the bounds, else what is wrong ("nests deeper than N levels", "expands to
    more than N values ..."). ``max_items`` caps the expanded count (shared references counted each time);
    ``shared_ratio`` caps it at ``shared_ratio * distinct + shared_slack``. Each distinct container is
    visited once; a reference cycle counts as too deep."""
    memo: dict[int, tuple[int, int]] = {}
    keep: list = []  # ids stay valid while their objects are referenced here
    distinct = [0]
    too_deep = f"nests deeper than {max_depth} levels"

    def limit() -> float:
        bound = float("inf") if shared_ratio is None else shared_ratio * distinct[0] + shared_slack
        return bound if max_items is None else min(bound, max_items)

    def walk(node: Any, kids, depth: int) -> tuple[int, int]:
        key = id(node)
        if key in memo:
            return memo[key]
        if depth >= max_depth:
            raise _TooBig(too_deep)
        memo[key] = (0, max_depth + 1)  # seen again before it is done: a cycle
        keep.append(node)
        distinct[0] += 1
        size, height = 1, 0
        for kid in kids:
            if type(kid) in _LEAVES:
                size += 1
                distinct[0] += 1
                continue
            sub = _children(kid)
            if sub is None:
                size += 1
                distinct[0] += 1
                continue
            s, h = walk(kid, sub, depth + 1)
            if h >= max_depth:
                raise _TooBig(too_deep)
            size += s
            height = max(height, h + 1)
            if size > limit():
                what = (f"more than {max_items} values" if max_items is not None and limit() == max_items
                        else f"{size} values from {distinct[0]} distinct ones (shared references)")
                raise _TooBig(f"expands to {what}")
        if size > limit():
            raise _TooBig(f"expands to more than {max_items} values")
        memo[key] = (size, height)
        return size, height

    kids = _children(obj)
    if kids is None:
        return ""
    try:
        walk(obj, kids, 0)
    except _TooBig as exc:
        return str(exc)
    except RecursionError:
        return too_deep
    return ""
