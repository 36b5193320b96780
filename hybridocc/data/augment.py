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

GridMask (Chen et al. 2020) as SurroundOcc/BEVFormer apply it (``GridMask(use_h=True, use_w=True,
rotate=1, offset=False, ratio=0.5, mode=1, prob=0.7)``): on the normalised, padded (B*N, C, H, W) image
batch inside the model, in training only, one mask for the whole batch. Period d ~ U{2, ..., H-1}, stripe
width l = min(max(int(0.5 d + 0.5), 1), d - 1), phases st_h, st_w ~ U{0, ..., d-1}; rows
[d i + st_h, d i + st_h + l) and the same columns (i < floor(1.5 H / d), resp. 1.5 W) are stripes of a
1.5x canvas that is centre-cropped to H x W. ``rotate=1`` draws an angle from range(1), i.e. none;
``mode=1`` KEEPS the stripes and zeroes the (d - l) x (d - l) cells between them (about 1/4 of the
pixels); ``offset=False`` writes zeros. Draws come from torch's default CPU generator (saved with every
checkpoint, so resumed runs draw the same masks).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from PIL import Image
from torch import Tensor, nn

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


RESIZE_MODES = ("stretch", "width_crop")


def width_crop_geometry(src_hw: tuple[int, int], out_hw: tuple[int, int], name: str = "image"):
    """FB-Occ / BEVDet test-time resize + crop: scale s = W' / W (aspect kept), scaled size
    (floor(H W' / W), W'), then a crop of out_hw = (H', W') keeping the BOTTOM rows (BEVDet
    crop_h = (1 - 0) * H_s - H') and centred columns. 900x1600 -> 396x704 -> rows 140..395.
    Returns ((H_s, W_s), (top, left)) of the crop inside the scaled image."""
    h, w = int(src_hw[0]), int(src_hw[1])
    oh, ow = int(out_hw[0]), int(out_hw[1])
    sh = (h * ow) // w
    if sh < oh:
        raise ValueError(
            f"{name}: resize_mode width_crop scales {h}x{w} to {sh}x{ow}, lower than the requested height {oh}; "
            "use resize_mode stretch or a lower image_hw height"
        )
    return (sh, ow), (sh - oh, 0)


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
    resize_mode: str = "stretch",
) -> PreparedImage:
    """Run the full pipeline on one camera image: crop -> resize -> flip -> photometric -> normalise -> pad.

    image (H, W, 3) uint8 RGB; cam2img (3, 3) or (4, 4) intrinsics of that image.
    crop: (top, left, height, width) box of the source image to keep (None = all; SemanticKITTI:
    (0, 0, 370, 1220)); resize_hw: (H', W') size after the crop (None = keep); flip: mirror
    horizontally; photometric: a draw of :func:`sample_photometric` (None = none); mean/std in the
    output channel order (RGB if to_rgb else BGR). ``name`` labels errors (e.g. the file path).
    The pixel transform is u' = sx (u - left) (then W' - u' if flipped), v' = sy (v - top).
    resize_mode: "stretch" resizes to exactly resize_hw; "width_crop" (FB-Occ / BEVDet test transform,
    :func:`width_crop_geometry`) scales to width W' keeping the aspect ratio, then keeps the bottom H'
    rows (centred horizontally); the shift of that crop is folded into the matrix as well.
    """
    if resize_mode not in RESIZE_MODES:
        raise ValueError(f"{name}: resize_mode must be one of {RESIZE_MODES}, got {resize_mode!r}")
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
    post_top = post_left = 0
    if resize_hw is not None and resize_mode == "width_crop":
        scaled_hw, (post_top, post_left) = width_crop_geometry((h1, w1), resize_hw, name)
        img = resize_image(img, scaled_hw)
        sx, sy = scaled_hw[1] / w1, scaled_hw[0] / h1
        img = img[post_top : post_top + int(resize_hw[0]), post_left : post_left + int(resize_hw[1])]
    elif resize_hw is not None:
        img = resize_image(img, resize_hw)
        sx, sy = img.shape[1] / w1, img.shape[0] / h1
    else:
        sx = sy = 1.0
    h2, w2 = img.shape[:2]
    if flip:
        img = img[:, ::-1]
    m = pixel_transform_matrix(scale=(sx, sy), shift=(-sx * left - post_left, -sy * top - post_top),
                               flip_width=float(w2) if flip else None)
    planes = np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32)  # (3, H, W) RGB
    if photometric is not None:
        planes = _photometric_planar(planes, photometric)
    chw = torch.from_numpy(np.ascontiguousarray(_normalize_planar(planes, mean, std, to_rgb)))
    chw = pad_to_multiple(chw, pad_divisor)
    return PreparedImage(chw, m @ k, (int(chw.shape[1]), int(chw.shape[2])), (int(h2), int(w2)))



# --------------------------------------------------------------------------------------- GridMask
@dataclass(frozen=True)
class GridMaskParams:
    """One GridMask draw (module docstring): period, stripe width, row / column phase, in pixels."""

    d: int
    """Period."""
    l: int
    """Stripe width."""
    st_h: int
    """Row phase (first horizontal stripe starts here on the 1.5x canvas)."""
    st_w: int
    """Column phase."""


def sample_grid_mask(height: int, ratio: float = 0.5, generator: torch.Generator | None = None) -> GridMaskParams:
    """Draw d ~ U{2..height-1}, l = min(max(int(d ratio + 0.5), 1), d - 1), st_h, st_w ~ U{0..d-1}."""
    if height < 3:
        raise ValueError(f"GridMask: image height must be >= 3, got {height}")
    d = int(torch.randint(2, int(height), (), generator=generator))
    l = min(max(int(d * ratio + 0.5), 1), d - 1)
    st = torch.randint(0, d, (2,), generator=generator)
    return GridMaskParams(d, l, int(st[0]), int(st[1]))


def _stripes(n: int, params_d: int, l: int, start: int) -> Tensor:
    """(n,) bool: index r of a canvas of n lies in a stripe [d i + start, d i + start + l), i < n // d."""
    k = torch.arange(n) - start
    return (k >= 0) & (k % params_d < l) & (k // params_d < n // params_d)


def grid_mask(height: int, width: int, params: GridMaskParams, use_h: bool = True, use_w: bool = True,
              mode: int = 1) -> Tensor:
    """(H, W) float32 multiplier in {0, 1}: the centre H x W crop of the 1.5x canvas; stripes (rows if
    use_h, columns if use_w) are 0 and the rest 1 for mode 0, inverted for mode 1 (SurroundOcc's)."""
    if mode not in (0, 1):
        raise ValueError(f"GridMask: mode must be 0 or 1, got {mode}")
    hh, ww = int(1.5 * height), int(1.5 * width)
    stripe = torch.zeros(hh, ww, dtype=torch.bool)
    if use_h:
        stripe |= _stripes(hh, params.d, params.l, params.st_h)[:, None]
    if use_w:
        stripe |= _stripes(ww, params.d, params.l, params.st_w)[None, :]
    top, left = (hh - height) // 2, (ww - width) // 2
    keep = ~stripe if mode == 0 else stripe
    return keep[top : top + height, left : left + width].float()


class GridMask(nn.Module):
    """Training-time GridMask of an image batch (module docstring); identity in eval mode.

    prob: chance that a batch is masked (SurroundOcc 0.7). forward(images (..., H, W)) -> same shape and
    dtype; one mask for every image and channel of the call.
    """

    def __init__(self, prob: float = 0.7, ratio: float = 0.5, use_h: bool = True, use_w: bool = True,
                 mode: int = 1) -> None:
        super().__init__()
        if not 0.0 <= prob <= 1.0 or not 0.0 < ratio < 1.0 or mode not in (0, 1):
            raise ValueError(
                f"GridMask: expected prob in [0, 1], ratio in (0, 1), mode 0/1; got {prob}, {ratio}, {mode}"
            )
        self.prob, self.ratio, self.mode = float(prob), float(ratio), int(mode)
        self.use_h, self.use_w = bool(use_h), bool(use_w)
        self.last_params: GridMaskParams | None = None
        """The draw of the latest masked call (None when it was not masked)."""

    def forward(self, images: Tensor) -> Tensor:
        self.last_params = None
        if not self.training or self.prob == 0.0:
            return images
        if float(torch.rand(())) >= self.prob:
            return images
        h, w = images.shape[-2:]
        self.last_params = sample_grid_mask(int(h), self.ratio)
        mask = grid_mask(int(h), int(w), self.last_params, self.use_h, self.use_w, self.mode)
        return images * mask.to(device=images.device, dtype=images.dtype)

    def extra_repr(self) -> str:
        return f"prob={self.prob}, ratio={self.ratio}, use_h={self.use_h}, use_w={self.use_w}, mode={self.mode}"
