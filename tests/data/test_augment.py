"""Image pipeline: geometry bookkeeping (crop/resize/flip vs manual arithmetic and image content),
padding, normalisation, photometric distortion (ranges, determinism, HSV against colorsys)."""

from __future__ import annotations

import colorsys

import numpy as np
import pytest
import torch

from hybridocc.data.augment import (
    PhotometricParams,
    apply_photometric,
    hsv_to_rgb,
    prepare_image,
    rgb_to_hsv,
    sample_photometric,
)

K = np.array([[100.0, 0.0, 80.0], [0.0, 100.0, 45.0], [0.0, 0.0, 1.0]])


def _project(cam2img: np.ndarray, p_cam: np.ndarray) -> tuple[float, float]:
    q = cam2img @ np.append(p_cam, 1.0)
    return q[0] / q[2], q[1] / q[2]


def _white_square_image(u: float, v: float, half: int = 6, hw=(90, 160)) -> np.ndarray:
    img = np.zeros((*hw, 3), dtype=np.uint8)
    r, c = int(np.floor(v)), int(np.floor(u))
    img[r - half : r + half, c - half : c + half] = 255
    return img


def _centroid(chw: torch.Tensor) -> tuple[float, float]:
    """Intensity centroid (u, v) in continuous pixel coordinates (pixel centres at +0.5)."""
    w = chw[0].double().clamp_min(0)
    rows, cols = torch.meshgrid(torch.arange(w.shape[0]), torch.arange(w.shape[1]), indexing="ij")
    s = w.sum()
    return float((w * (cols + 0.5)).sum() / s), float((w * (rows + 0.5)).sum() / s)


@pytest.mark.parametrize("flip", [False, True])
def test_point_lands_on_same_content_after_crop_resize_flip(flip: bool) -> None:
    p_cam = np.array([0.9, 0.35, 5.0])  # projects to u = 98, v = 52 in the 160 x 90 source image
    k4 = np.eye(4)
    k4[:3, :3] = K
    u0, v0 = _project(k4, p_cam)
    assert (u0, v0) == pytest.approx((98.0, 52.0))
    img = _white_square_image(u0, v0)
    crop = (10, 20, 72, 128)  # top, left, height, width
    out = prepare_image(img, K, crop=crop, resize_hw=(36, 96), flip=flip)
    sx, sy = 96 / 128, 36 / 72
    u_exp = sx * (u0 - 20)
    v_exp = sy * (v0 - 10)
    if flip:
        u_exp = 96 - u_exp
    u1, v1 = _project(out.cam2img, p_cam)
    assert (u1, v1) == pytest.approx((u_exp, v_exp), abs=1e-9)
    assert out.input_hw == (36, 96) and out.content_hw == (36, 96)
    # the content under the projected pixel is the white square, and its centroid is the point
    assert float(out.image[0, int(v1), int(u1)]) == pytest.approx(255.0, abs=1.0)
    cu, cv = _centroid(out.image)
    assert (cu, cv) == pytest.approx((u1, v1), abs=0.3)


def test_native_size_identity_and_original_matrix() -> None:
    img = np.random.default_rng(0).integers(0, 256, (90, 160, 3), dtype=np.uint8)
    out = prepare_image(img, K, to_rgb=True)
    np.testing.assert_allclose(out.cam2img[:3, :3], K)
    assert torch.equal(out.image, torch.from_numpy(img.transpose(2, 0, 1).astype(np.float32)))


def test_padding_size_and_zero_fill() -> None:
    img = np.full((900, 1600, 3), 200, dtype=np.uint8)
    out = prepare_image(img, K, pad_divisor=32, mean=(1.0, 2.0, 3.0))
    assert out.input_hw == (928, 1600) and out.content_hw == (900, 1600) and out.image.shape == (3, 928, 1600)
    assert torch.all(out.image[:, 900:] == 0)
    np.testing.assert_allclose(out.cam2img[:3, :3], K)  # padding moves no pixel
    kitti = np.full((370, 1226, 3), 7, dtype=np.uint8)
    out = prepare_image(kitti, K, crop=(0, 0, 370, 1220), pad_divisor=32)
    assert out.input_hw == (384, 1248) and out.content_hw == (370, 1220)
    assert torch.all(out.image[:, :370, :1220] == 7) and torch.all(out.image[:, 370:] == 0) and torch.all(out.image[:, :, 1220:] == 0)


def test_normalisation_values_rgb_and_bgr() -> None:
    img = np.zeros((4, 5, 3), dtype=np.uint8)
    img[...] = (10, 20, 30)  # R, G, B
    bgr = prepare_image(img, K, mean=(103.530, 116.280, 123.675), std=(1.0, 1.0, 1.0), to_rgb=False)
    np.testing.assert_allclose(bgr.image[:, 0, 0].numpy(), [30 - 103.530, 20 - 116.280, 10 - 123.675], rtol=1e-6)
    rgb = prepare_image(img, K, mean=(123.675, 116.28, 103.53), std=(58.395, 57.12, 57.375), to_rgb=True)
    np.testing.assert_allclose(
        rgb.image[:, 0, 0].numpy(), [(10 - 123.675) / 58.395, (20 - 116.28) / 57.12, (30 - 103.53) / 57.375], rtol=1e-6
    )


def test_bad_inputs_raise_clear_errors() -> None:
    img = np.zeros((10, 12, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match="does not fit"):
        prepare_image(img, K, crop=(0, 0, 11, 12), name="cam.jpg")
    with pytest.raises(ValueError, match="uint8"):
        prepare_image(img.astype(np.float32), K)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        prepare_image(img[..., 0], K)
    with pytest.raises(ValueError, match="std"):
        prepare_image(img, K, std=(1.0, 0.0, 1.0))


# ----------------------------------------------------------------------------------- photometric
def test_hsv_matches_colorsys() -> None:
    rgb = np.random.default_rng(1).uniform(0, 255, (500, 3))
    rgb[:5] = rgb[:5, :1]  # greys: hue 0, saturation 0
    hsv = rgb_to_hsv(rgb)
    ref = np.array([colorsys.rgb_to_hsv(*(p / 255.0)) for p in rgb])
    np.testing.assert_allclose(hsv[:, 0], ref[:, 0] * 360.0, atol=1e-9)
    np.testing.assert_allclose(hsv[:, 1], ref[:, 1], atol=1e-12)
    np.testing.assert_allclose(hsv[:, 2], ref[:, 2] * 255.0, atol=1e-9)
    np.testing.assert_allclose(hsv_to_rgb(hsv), rgb, atol=1e-9)


def test_photometric_steps_each_do_what_they_say() -> None:
    img = np.zeros((1, 1, 3), dtype=np.uint8)
    img[...] = (200, 100, 50)
    np.testing.assert_allclose(apply_photometric(img, PhotometricParams(brightness=10.0))[0, 0], [210, 110, 60])
    np.testing.assert_allclose(apply_photometric(img, PhotometricParams(contrast=1.5))[0, 0], [255, 150, 75])  # clipped
    np.testing.assert_allclose(apply_photometric(img, PhotometricParams(channel_order=(2, 0, 1)))[0, 0], [50, 200, 100])
    h, s, v = colorsys.rgb_to_hsv(200 / 255, 100 / 255, 50 / 255)
    want = np.array(colorsys.hsv_to_rgb((h + 18 / 360) % 1.0, s * 0.5, v)) * 255
    got = apply_photometric(img, PhotometricParams(saturation=0.5, hue=18.0))[0, 0]
    np.testing.assert_allclose(got, want, atol=1e-3)
    assert apply_photometric(img, PhotometricParams()).dtype == np.float32


def test_sample_photometric_ranges_rates_and_determinism() -> None:
    draws = [sample_photometric(np.random.default_rng(s)) for s in range(400)]
    for name, lo, hi in (("brightness", -32, 32), ("contrast", 0.5, 1.5), ("saturation", 0.5, 1.5), ("hue", -18, 18)):
        vals = [getattr(d, name) for d in draws if getattr(d, name) is not None]
        assert 140 < len(vals) < 260, name  # each step is on with p = 0.5
        assert lo <= min(vals) and max(vals) <= hi
    swaps = [d.channel_order for d in draws if d.channel_order is not None]
    assert 140 < len(swaps) < 260 and all(sorted(p) == [0, 1, 2] for p in swaps)
    assert sample_photometric(np.random.default_rng(7)) == sample_photometric(np.random.default_rng(7))
    assert 100 < sum(d.contrast_first for d in draws) < 300


def test_pixel_transform_is_depth_independent() -> None:
    """A pixel shift must act on u = (u*d)/d for every depth d (points on one ray stay on one pixel)."""
    from hybridocc.data.augment import pixel_transform_matrix

    m = pixel_transform_matrix(scale=(0.5, 0.25), shift=(-3.0, -7.0), flip_width=40.0)
    for d in (0.5, 1.0, 4.0, 60.0):
        q = m @ np.array([10.0 * d, 100.0 * d, d, 1.0])
        assert (q[0] / q[2], q[1] / q[2]) == pytest.approx((40.0 - (0.5 * 10.0 - 3.0), 0.25 * 100.0 - 7.0))
        assert q[2] == pytest.approx(d) and q[3] == 1.0


# ------------------------------------------------------------------------- FB-Occ resize + crop
from hybridocc.data.augment import (  # noqa: E402
    GridMask,
    GridMaskParams,
    grid_mask,
    resize_image,
    sample_grid_mask,
    width_crop_geometry,
)


@pytest.mark.parametrize("flip", [False, True])
def test_width_crop_keeps_aspect_and_moves_the_point_with_the_content(flip: bool) -> None:
    """900x1600 -> 396x704 (x 0.44 on both axes) -> bottom 256 rows; a point keeps its content."""
    assert width_crop_geometry((900, 1600), (256, 704)) == ((396, 704), (140, 0))
    kk = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
    p_cam = np.array([2.0, 1.5, 12.0])
    k4 = np.eye(4)
    k4[:3, :3] = kk
    u0, v0 = _project(k4, p_cam)
    img = _white_square_image(u0, v0, half=14, hw=(900, 1600))
    out = prepare_image(img, kk, resize_hw=(256, 704), resize_mode="width_crop", flip=flip)
    assert out.input_hw == (256, 704) and out.content_hw == (256, 704)
    m = out.cam2img @ np.linalg.inv(k4)  # the pixel transform
    assert abs(m[0, 0]) == pytest.approx(0.44) and m[1, 1] == pytest.approx(0.44)  # aspect kept
    u1, v1 = _project(out.cam2img, p_cam)
    u_exp = 0.44 * u0
    assert (u1, v1) == pytest.approx((704 - u_exp if flip else u_exp, 0.44 * v0 - 140), abs=1e-9)
    cu, cv = _centroid(out.image)
    assert (cu, cv) == pytest.approx((u1, v1), abs=0.5)
    # the pixels are the bottom rows of the aspect-preserving resize
    ref = resize_image(img, (396, 704))[140:]
    if flip:
        ref = ref[:, ::-1]
    assert torch.equal(out.image, torch.from_numpy(np.ascontiguousarray(ref.transpose(2, 0, 1))).float())
    stretched = prepare_image(img, kk, resize_hw=(256, 704))
    ms = stretched.cam2img @ np.linalg.inv(k4)
    assert ms[1, 1] == pytest.approx(256 / 900) and ms[0, 0] == pytest.approx(0.44)  # the plain resize squashes
    with pytest.raises(ValueError, match="width_crop"):
        prepare_image(img, kk, resize_hw=(500, 704), resize_mode="width_crop")
    with pytest.raises(ValueError, match="resize_mode"):
        prepare_image(img, kk, resize_hw=(256, 704), resize_mode="squash")


# ----------------------------------------------------------------------------------- GridMask
def _grid_mask_reference(h: int, w: int, p: GridMaskParams, use_h=True, use_w=True, mode=1) -> np.ndarray:
    """Written from SurroundOcc's GridMask.forward, loop by loop (rotate=1: no rotation; offset=False)."""
    hh, ww = int(1.5 * h), int(1.5 * w)
    mask = np.ones((hh, ww), np.float32)
    if use_h:
        for i in range(hh // p.d):
            s = p.d * i + p.st_h
            mask[s : min(s + p.l, hh), :] = 0
    if use_w:
        for i in range(ww // p.d):
            s = p.d * i + p.st_w
            mask[:, s : min(s + p.l, ww)] = 0
    mask = mask[(hh - h) // 2 : (hh - h) // 2 + h, (ww - w) // 2 : (ww - w) // 2 + w]
    return 1 - mask if mode == 1 else mask


def test_grid_mask_matches_surroundocc_reference() -> None:
    g = torch.Generator().manual_seed(0)
    for h, w in ((96, 160), (31, 57), (928, 1600)):
        for _ in range(6 if h < 900 else 2):
            p = sample_grid_mask(h, generator=g)
            assert 2 <= p.d < h and p.l == min(max(int(p.d * 0.5 + 0.5), 1), p.d - 1) and 0 <= p.st_h < p.d
            for use_h, use_w, mode in ((True, True, 1), (True, False, 0), (False, True, 1)):
                ours = grid_mask(h, w, p, use_h, use_w, mode).numpy()
                assert ours.shape == (h, w)
                np.testing.assert_array_equal(ours, _grid_mask_reference(h, w, p, use_h, use_w, mode))
    # mode 1 keeps the stripes and zeroes the (d - l)^2 cells: about a quarter of the pixels
    zeros = [1 - float(grid_mask(928, 1600, sample_grid_mask(928, generator=g)).mean()) for _ in range(40)]
    assert 0.15 < float(np.mean(zeros)) < 0.35


def test_grid_mask_module_train_only_and_probability() -> None:
    torch.manual_seed(0)
    x = torch.randn(4, 3, 40, 64) + 5
    gm = GridMask(prob=1.0)
    y = gm(x)
    assert gm.last_params is not None
    mask = grid_mask(40, 64, gm.last_params)
    assert torch.equal(y, x * mask)  # one mask for every image and channel of the batch
    assert 0 < int((y == 0).sum()) < y.numel()
    gm.eval()
    assert gm(x) is x and gm.last_params is None
    half = GridMask(prob=0.7).train()
    hits = 0
    for _ in range(300):
        half(x)
        hits += half.last_params is not None
    assert 0.6 < hits / 300 < 0.8
    assert GridMask(prob=0.0)(x) is x
    with pytest.raises(ValueError, match="GridMask"):
        GridMask(prob=1.5)


def test_encoder_applies_grid_mask_in_training_only() -> None:
    from hybridocc.config import load_config
    from hybridocc.model.build import build_encoder

    cfg = load_config("nuscenes", overrides=["model.backbone.name=resnet18", "model.backbone.fpn_channels=8",
                                              "data.grid_mask_prob=1.0"])
    enc = build_encoder(cfg)
    assert isinstance(enc.grid_mask, GridMask) and enc.grid_mask.prob == 1.0
    x = torch.randn(1, 2, 3, 64, 64)
    enc.train()
    enc(x)
    assert enc.grid_mask.last_params is not None
    enc.eval()
    with torch.no_grad():
        enc(x)
    assert enc.grid_mask.last_params is None
    assert build_encoder(load_config("synthetic")).grid_mask is None  # the CPU demo keeps it off
    assert load_config("nuscenes").data.grid_mask and load_config("surroundocc").data.grid_mask
    assert not load_config("occ3d").data.grid_mask  # FB-Occ has none
