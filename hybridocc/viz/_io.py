"""Atomic writers of hybridocc.viz (temp file in the target folder, then renamed: :mod:`hybridocc.fileio`)."""

from __future__ import annotations

import os
from pathlib import Path

from matplotlib.figure import Figure

from hybridocc.fileio import atomic_open, write_bytes

atomic_write_bytes = write_bytes
"""Write ``data`` to ``path`` atomically (creating the parent folder). Returns the path."""


def save_figure(fig: Figure, path: str | os.PathLike) -> Path:
    """savefig to a temp file beside ``path``, then os.replace. The format comes from the extension."""
    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    supported = fig.canvas.get_supported_filetypes()
    if fmt not in supported:
        raise ValueError(f"{path}: cannot write a figure as {fmt or 'no extension'!r}; use one of {sorted(supported)}")
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format=fmt, dpi=fig.dpi)
    return path
