"""Camera images (JPEG/PNG) read through Pillow with a forced full decode."""

from __future__ import annotations

import os

import numpy as np
from PIL import Image, UnidentifiedImageError

from hybridocc.data.formats._io import FormatError, require_file


WIDE_MODES = ("I;16", "I;16L", "I;16B", "I;16N", "I")
"""Pillow modes of 16-bit (and 32-bit integer) grey images: scaled to 8 bits by their bit depth, since
Pillow's own conversion to RGB clips every value above 255 to white."""


def _wide_grey_to_rgb(img: Image.Image, p) -> np.ndarray:
    """A 16-bit grey image (Pillow mode I;16* or I holding 0..65535) -> (H, W, 3) uint8, value >> 8."""
    values = np.asarray(img)
    if values.size and (int(values.min()) < 0 or int(values.max()) > 65535):
        raise FormatError(f"{p}: a {img.mode} grey image with values {int(values.min())}..{int(values.max())}: "
                          "expected 8-bit or 16-bit (0..65535) camera images")
    grey = (values.astype(np.uint32) >> 8).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)


def read_image_rgb(path: str | os.PathLike) -> np.ndarray:
    """Read an image -> (H, W, 3) uint8 RGB (grey / palette / RGBA converted to RGB; 16-bit grey scaled to
    8 bits by its depth).

    Raises FileNotFoundError if absent and FormatError if the file is not an image or is truncated or
    corrupt (the whole image is decoded here, so a short JPEG fails now, not later in a worker), or holds
    floating-point pixels (mode F), which have no defined 8-bit scale.
    """
    p = require_file(path, "image file")
    try:
        with Image.open(p) as img:
            img.load()
            if img.mode in WIDE_MODES:
                arr = _wide_grey_to_rgb(img, p)
            elif img.mode == "F":
                raise FormatError(f"{p}: a 32-bit floating-point image (mode F): expected 8-bit or 16-bit "
                                  "camera images")
            else:
                rgb = img if img.mode == "RGB" else img.convert("RGB")
                arr = np.asarray(rgb, dtype=np.uint8)
    except FormatError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise FormatError(f"{p}: unreadable or truncated image ({type(err).__name__}: {err})") from err
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise FormatError(f"{p}: decoded image has shape {arr.shape}, expected (H, W, 3)")
    return arr
