"""Camera images (JPEG/PNG) read through Pillow with a forced full decode."""

from __future__ import annotations

import os

import numpy as np
from PIL import Image, UnidentifiedImageError

from hybridocc.data.formats._io import FormatError, require_file


def read_image_rgb(path: str | os.PathLike) -> np.ndarray:
    """Read an image -> (H, W, 3) uint8 RGB (grey / palette / RGBA converted to RGB).

    Raises FileNotFoundError if absent and FormatError if the file is not an image or is truncated or
    corrupt (the whole image is decoded here, so a short JPEG fails now, not later in a worker).
    """
    p = require_file(path, "image file")
    try:
        with Image.open(p) as img:
            img.load()
            rgb = img if img.mode == "RGB" else img.convert("RGB")
            arr = np.asarray(rgb, dtype=np.uint8)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise FormatError(f"{p}: unreadable or truncated image ({type(err).__name__}: {err})") from err
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise FormatError(f"{p}: decoded image has shape {arr.shape}, expected (H, W, 3)")
    return arr
