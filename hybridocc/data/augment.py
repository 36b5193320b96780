"""Image pipeline: crop -> resize -> flip -> photometric -> normalise -> pad, updating the intrinsics.

Input images are uint8 RGB (H, W, 3) numpy arrays. Every geometric step is folded into one 4x4 pixel
transform (:func:`pixel_transform_matrix`), applied as ``cam2img_new = M @ cam2img``; then
``lidar2img = cam2img_new @ lidar2cam``. Projected points are homogeneous ``(u*d, v*d, d, 1)``, so a
pixel shift u -> u + c is the entry M[0, 2] = c (it scales with d), never M[0, 3]. Padding
(bottom/right) does not move pixels, so it leaves the matrices unchanged; only the input size grows.

Photometric distortion follows SurroundOcc's ``PhotoMetricDistortionMultiViewImage`` (anchors §1.3):
brightness +-32, contrast x[0.5, 1.5] (before or after the HSV part), saturation x[0.5, 1.5],
hue +-18 degrees, random channel permutation; each with probability 0.5, drawn from a
``np.random.Generator`` so a sample's augmentation is reproducible. Values are clipped to [0, 255]
once at the end (the source image was uint8).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from PIL import Image
from torch import Tensor

from hybridocc.geometry import intrinsic_4x4


# ------------------------------------------------------------------------------------ photometric
@dataclass(frozen=True)
class PhotometricParams:
    """One draw of the distortion; ``None`` = that step is skipped."""

    brightness: float | None = None
    """Added to every channel (in [-32, 32])."""
    contrast: float | None = None
    """Multiplies every channel (in [0.5, 1.5])."""
    contrast_first: bool = True
    """Contrast before (True) or after (False) the HSV steps."""
    saturation: float | None = None
    """Multiplies S (in [0.5, 1.5])."""
    hue: float | None = None
    """Added to H in degrees (in [-18, 18]), wrapped to [0, 360)."""
    channel_order: tuple[int, int, int] | None = None
    """Permutation of the 3 channels."""


def sample_photometric(
    rng: np.random.Generator,
    brightness_delta: float = 32.0,
    contrast_range: tuple[float, float] = (0.5, 1.5),
    saturation_range: tuple[float, float] = (0.5, 1.5),
    hue_delta: float = 18.0,
    prob: float = 0.5,
) -> PhotometricParams:
    """Draw the distortion parameters of one image (a fixed number of draws, whatever is enabled)."""
    on = rng.random(5) < prob
    b = rng.uniform(-brightness_delta, brightness_delta)
    c = rng.uniform(*contrast_range)
    first = bool(rng.integers(2))
    s = rng.uniform(*saturation_range)
    hu = rng.uniform(-hue_delta, hue_delta)
    perm = tuple(int(i) for i in rng.permutation(3))
    return PhotometricParams(
        brightness=float(b) if on[0] else None,
        contrast=float(c) if on[1] else None,
        contrast_first=first,
        saturation=float(s) if on[2] else None,
        hue=float(hu) if on[3] else None,
        channel_order=perm if on[4] else None,
    )


def _hsv_planar(rgb: np.ndarray) -> np.ndarray:
    """(3, ...) float R, G, B planes -> (3, ...) H (degrees, [0, 360)), S ([0, 1]), V (= max channel)."""
    r, g, b = rgb[0], rgb[1], rgb[2]
    v = np.maximum(np.maximum(r, g), b)
    c = v - np.minimum(np.minimum(r, g), b)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(v > 0, c / v, 0)
        h = np.where(v == r, (g - b) / c, np.where(v == g, (b - r) / c + 2, (r - g) / c + 4))
    h = np.where(c > 0, np.mod(h * 60, 360), 0)
    return np.stack([h, s, v]).astype(rgb.dtype, copy=False)


def _rgb_planar(hsv: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_hsv_planar`. Channel n of (R, G, B) is V - V S clip(min(k, 4 - k), 0, 1) with
    k = (n0 + H / 60) mod 6, n0 = 5, 3, 1 (H wrapped)."""
    h6 = np.mod(hsv[0], 360) / 60
    vs = hsv[2] * hsv[1]
    out = np.empty_like(hsv)
    for ch, n0 in enumerate((5, 3, 1)):
        k = np.mod(n0 + h6, 6)
        out[ch] = hsv[2] - vs * np.clip(np.minimum(k, 4 - k), 0, 1)
    return out


def _float_planes(arr) -> np.ndarray:
    a = np.asarray(arr)
    return np.moveaxis(a if a.dtype.kind == "f" else a.astype(np.float64), -1, 0)


def rgb_to_hsv(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) float RGB -> (..., 3) HSV with H in degrees [0, 360), S in [0, 1], V = max channel."""
    return np.moveaxis(_hsv_planar(_float_planes(rgb)), 0, -1)


def hsv_to_rgb(hsv: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rgb_to_hsv` (H in degrees, any value; wrapped)."""
    return np.moveaxis(_rgb_planar(_float_planes(hsv)), 0, -1)


def _photometric_planar(img: np.ndarray, params: PhotometricParams) -> np.ndarray:
    """img (3, H, W) float32 RGB planes 0..255 -> distorted (3, H, W) float32 clipped to [0, 255]."""
    if params.brightness is not None:
        img = img + np.float32(params.brightness)
    if params.contrast is not None and params.contrast_first:
        img = img * np.float32(params.contrast)
    if params.saturation is not None or params.hue is not None:
        hsv = _hsv_planar(img)
        if params.saturation is not None:
            hsv[1] *= np.float32(params.saturation)
        if params.hue is not None:
            hsv[0] = np.mod(hsv[0] + np.float32(params.hue), 360)
        img = _rgb_planar(hsv)
    if params.contrast is not None and not params.contrast_first:
        img = img * np.float32(params.contrast)
    if params.channel_order is not None:
        img = img[list(params.channel_order)]
    return np.clip(img, 0, 255).astype(np.float32, copy=False)


def apply_photometric(image: np.ndarray, params: PhotometricParams) -> np.ndarray:
    """image (H, W, 3) float or uint8 RGB (0..255) -> distorted float32 (H, W, 3), clipped to [0, 255]."""
    planes = np.ascontiguousarray(np.moveaxis(np.asarray(image, dtype=np.float32), -1, 0))
    return np.ascontiguousarray(np.moveaxis(_photometric_planar(planes, params), 0, -1))


# -------------------------------------------------------------------------------------- geometry
def pixel_transform_matrix(
    scale: tuple[float, float] = (1.0, 1.0),
    shift: tuple[float, float] = (0.0, 0.0),
    flip_width: float | None = None,
) -> np.ndarray:
    """4x4 M with M @ (u*d, v*d, d, 1) = (u'*d, v'*d, d, 1) for u' = sx*u + tx, v' = sy*v + ty, then
    u' -> flip_width - u' when flip_width is given.

    (hybridocc.geometry.image_transform_matrix puts the shift in column 3, which adds it to u*d instead
    of u; this one is used until that is fixed.)
    """
    sx, sy = scale
    tx, ty = shift
    m = np.eye(4)
    m[0, 0], m[1, 1] = sx, sy
    m[0, 2], m[1, 2] = tx, ty
    if flip_width is not None:
        f = np.eye(4)
        f[0, 0], f[0, 2] = -1.0, float(flip_width)
        m = f @ m
    return m


def _check_image(image: np.ndarray, name: str) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"{name}: expected an RGB image (H, W, 3), got shape {img.shape}")
    if img.dtype != np.uint8:
        raise ValueError(f"{name}: expected dtype uint8, got {img.dtype}")
    return img


def resize_image(image: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """Bilinear resize (Pillow) of uint8 (H, W, 3) to out_hw = (H', W'). Pixel coords scale exactly:
    u' = u * W'/W, v' = v * H'/H (continuous convention)."""
    h, w = int(out_hw[0]), int(out_hw[1])
    if h < 1 or w < 1:
        raise ValueError(f"resize: expected positive (H, W), got {out_hw}")
    if image.shape[:2] == (h, w):
        return image
    return np.asarray(Image.fromarray(image).resize((w, h), Image.BILINEAR))


def pad_to_multiple(chw: Tensor, divisor: int) -> Tensor:
    """(C, H, W) -> (C, Hp, Wp) zero-padded at the bottom/right, Hp, Wp multiples of divisor."""
    if divisor < 1:
        raise ValueError(f"pad_divisor must be >= 1, got {divisor}")
    c, h, w = chw.shape
    hp, wp = -(-h // divisor) * divisor, -(-w // divisor) * divisor
    if (hp, wp) == (h, w):
        return chw
    out = chw.new_zeros((c, hp, wp))
    out[:, :h, :w] = chw
    return out


def _check_mean_std(mean, std) -> tuple[np.ndarray, np.ndarray]:
    mean_a = np.asarray(mean, dtype=np.float64).reshape(-1)
    std_a = np.asarray(std, dtype=np.float64).reshape(-1)
    if mean_a.shape != (3,) or std_a.shape != (3,):
        raise ValueError(f"normalize: mean and std need 3 values, got {mean_a.tolist()}, {std_a.tolist()}")
    if (std_a <= 0).any():
        raise ValueError(f"normalize: std must be > 0, got {std_a.tolist()}")
    return mean_a, std_a


def _normalize_planar(planes: np.ndarray, mean, std, to_rgb: bool) -> np.ndarray:
    """(3, H, W) RGB 0..255 -> (3, H, W) float32 (x - mean) / std, RGB if to_rgb else BGR order."""
    mean_a, std_a = _check_mean_std(mean, std)
    if not to_rgb:
        planes = planes[::-1]
    scale = (1.0 / std_a).astype(np.float32)[:, None, None]
    return (planes.astype(np.float32, copy=False) - mean_a.astype(np.float32)[:, None, None]) * scale


def normalize(image: np.ndarray, mean, std, to_rgb: bool) -> np.ndarray:
    """RGB (H, W, 3) 0..255 -> (H, W, 3) float32 ((x - mean) / std), channels RGB if to_rgb else BGR.
    mean/std are given in the output channel order."""
    planes = np.moveaxis(np.asarray(image, dtype=np.float32), -1, 0)
    return np.ascontiguousarray(np.moveaxis(_normalize_planar(planes, mean, std, to_rgb), 0, -1))


class PreparedImage(NamedTuple):
    """Output of :func:`prepare_image`."""

    image: Tensor
    """(3, Hp, Wp) float32, normalised, zero-padded bottom/right."""
    cam2img: np.ndarray
    """(4, 4) float64: camera frame -> input pixels (all geometric steps applied)."""
    input_hw: tuple[int, int]
    """(Hp, Wp) padded size; uv are normalised by it."""
    content_hw: tuple[int, int]
    """(H, W) of the real image content before padding (pixels beyond it are padding)."""


def prepare_image(
    image: np.ndarray,
    cam2img,
    *,
    crop: tuple[int, int, int, int] | None = None,
    resize_hw: tuple[int, int] | None = None,
    flip: bool = False,
    photometric: PhotometricParams | None = None,
    mean=(0.0, 0.0, 0.0),
    std=(1.0, 1.0, 1.0),
    to_rgb: bool = True,
    pad_divisor: int = 1,
    name: str = "image",
) -> PreparedImage:
    """Run the full pipeline on one camera image: crop -> resize -> flip -> photometric -> normalise -> pad.

    image (H, W, 3) uint8 RGB; cam2img (3, 3) or (4, 4) intrinsics of that image.
    crop: (top, left, height, width) box of the source image to keep (None = all; SemanticKITTI:
    (0, 0, 370, 1220)); resize_hw: (H', W') size after the crop (None = keep); flip: mirror
    horizontally; photometric: a draw of :func:`sample_photometric` (None = none); mean/std in the
    output channel order (RGB if to_rgb else BGR). ``name`` labels errors (e.g. the file path).
    The pixel transform is u' = sx (u - left) (then W' - u' if flipped), v' = sy (v - top).
    """
    img = _check_image(image, name)
    k = intrinsic_4x4(cam2img)
    top = left = 0
    if crop is not None:
        top, left, ch, cw = (int(c) for c in crop)
        h0, w0 = img.shape[:2]
        if top < 0 or left < 0 or ch < 1 or cw < 1 or top + ch > h0 or left + cw > w0:
            raise ValueError(
                f"{name}: crop (top={top}, left={left}, height={ch}, width={cw}) does not fit the "
                f"{h0}x{w0} (H x W) image"
            )
        img = img[top : top + ch, left : left + cw]
    h1, w1 = img.shape[:2]
    if resize_hw is not None:
        img = resize_image(img, resize_hw)
    h2, w2 = img.shape[:2]
    sx, sy = w2 / w1, h2 / h1
    if flip:
        img = img[:, ::-1]
    m = pixel_transform_matrix(scale=(sx, sy), shift=(-sx * left, -sy * top), flip_width=float(w2) if flip else None)
    planes = np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32)  # (3, H, W) RGB
    if photometric is not None:
        planes = _photometric_planar(planes, photometric)
    chw = torch.from_numpy(np.ascontiguousarray(_normalize_planar(planes, mean, std, to_rgb)))
    chw = pad_to_multiple(chw, pad_divisor)
    return PreparedImage(chw, m @ k, (int(chw.shape[1]), int(chw.shape[2])), (int(h2), int(w2)))
