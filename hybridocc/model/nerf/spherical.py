"""Per-camera image features resampled onto a spherical (angular) grid (SceneRF §3.2, anchors §3.2).

Each camera's feature map X_l (computed on the padded network input of size ``image_hw``) is resampled
onto an angular grid that covers the camera's field of view extended by ``margin_deg`` (vertical,
horizontal) on each side, so 3D points just outside the image still land on the map. The image
extent used for the field of view is the PADDED size: the feature map covers the padded image, and the
padding rows/columns are part of what the features describe (zeros in, whatever the backbone made of
them out). The angular grid follows ``hybridocc.geometry.SphericalMapping`` (one per camera and batch
element: augmentation changes intrinsics), computed for all cameras at once with tensor ops on the
features' device (no numpy round trip; ``SphericalMapping`` is the reference the tests compare with); its
size is (round(h * sv), round(w * sh)) with sv, sh the ratios of the extended to the image field of view
(maximum over the cameras, so one tensor holds every map) — the angular resolution then roughly matches
the feature map's. The map size is a shape, so the scales come back to the host: one read per
``SphereGeometry`` (the camera-only part of a build, which also carries the pinhole check of the
intrinsics); maps built on a shared geometry (the NeRF branch's levels, same cameras) read nothing.

Cells whose direction does not hit the image get zero features (the "no feature" value); a validity
channel (1 inside the image, 0 outside) is appended so the field can tell "no feature" from a feature
that happens to be zero. There is no sphere-space decoder here (SceneRF's hallucinates features
outside the image), so outside-image points are described by the validity channel and their PE only.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from hybridocc.geometry import direction_angles
from hybridocc.ops.bilinear import bilinear_taps

if TYPE_CHECKING:
    from hybridocc.model.transformer.depth_cue import CameraDepth

MAX_SPHERE_SCALE = 32.0
"""Bound on (sphere cells) / (feature-map cells) per camera; nuScenes / KITTI cameras need about 2-3."""
_OUTSIDE = -4.0  # normalised grid_sample coordinate far outside [-1, 1]: zero padding returns exactly 0


_BORDER_SAMPLES = 64  # points per image edge whose directions bound the field of view (SphericalMapping's)


@functools.lru_cache(maxsize=64)
def _border_pixels(image_hw: tuple[int, int], device: torch.device) -> Tensor:
    """(3, 4 * 64) float64 homogeneous pixels along the image border, as SphericalMapping.from_intrinsics
    samples it (a constant: made once per size and device)."""
    h, w = image_hw
    n = _BORDER_SAMPLES
    us = np.concatenate([np.linspace(0, w, n), np.full(n, w), np.linspace(w, 0, n), np.zeros(n)])
    vs = np.concatenate([np.zeros(n), np.linspace(0, h, n), np.full(n, h), np.linspace(h, 0, n)])
    return torch.from_numpy(np.stack([us, vs, np.ones_like(us)])).to(device)


def pinhole_errors(cam2img: Tensor) -> Tensor:
    """cam2img (..., 4, 4) -> (3,) float64 on its device: max |translation|, bottom-row error and third-row
    error against [[K, 0], [0, 1]] with K's last row (0, 0, 1) (zeros when there is no matrix)."""
    if cam2img.numel() == 0:
        return torch.zeros(3, dtype=torch.float64, device=cam2img.device)
    m = cam2img.detach()  # errors in the matrix's own dtype; the expected 0 / 1 entries without a host tensor
    trans = m[..., :3, 3].abs().amax()
    bottom = torch.maximum(m[..., 3, :3].abs().amax(), (m[..., 3, 3] - 1.0).abs().amax())
    third = torch.maximum(m[..., 2, :2].abs().amax(), (m[..., 2, 2] - 1.0).abs().amax())
    return torch.stack([trans, bottom, third]).to(torch.float64)


def _raise_if_not_pinhole(errors: list[float], where: str) -> None:
    trans, bottom, third = errors
    if trans > 1e-3 or bottom > 1e-6 or third > 1e-6:
        raise ValueError(
            f"{where}: cam2img must be a pinhole intrinsic [[K, 0], [0, 1]] with K's last row (0, 0, 1) "
            f"(max |translation| {trans:.3g}, bottom-row error {bottom:.3g}, third-row error {third:.3g})"
        )


def check_pinhole(cam2img: Tensor, where: str) -> None:
    """cam2img (..., 4, 4) must be [[K, 0], [0, 1]]: rays start at the camera-frame origin (one host read)."""
    if cam2img.ndim < 2 or cam2img.shape[-2:] != (4, 4):
        raise ValueError(f"{where}: cam2img must be (..., 4, 4), got {tuple(cam2img.shape)}")
    _raise_if_not_pinhole(pinhole_errors(cam2img).tolist(), where)


def sphere_ranges(k: Tensor, image_hw: tuple[int, int], margin_deg: tuple[float, float]) -> tuple[Tensor, Tensor]:
    """SphericalMapping.from_intrinsics for C cameras at once, on k's device.

    k (C, 3, 3) float64 intrinsics -> h_range, v_range (C, 2) float64 degrees: the extremes of the border
    directions, extended by margin_deg = (vertical, horizontal) on each side."""
    pix = _border_pixels((int(image_hw[0]), int(image_hw[1])), k.device)  # (3, P)
    k_inv, _ = torch.linalg.inv_ex(k)  # no error check (a sync); a pinhole K is always invertible
    rays = (k_inv @ pix).transpose(1, 2)  # (C, 3, 3) @ (3, P) -> (C, 3, P) -> (C, P, 3)
    hh, vv = direction_angles(rays)  # (C, P) each
    mv, mh = margin_deg
    h_range = torch.stack([hh.amin(1) - mh, hh.amax(1) + mh], 1)
    v_range = torch.stack([vv.amin(1) - mv, vv.amax(1) + mv], 1)
    return h_range, v_range


def sphere_directions(h_range: Tensor, v_range: Tensor, sphere_hw: tuple[int, int]) -> Tensor:
    """SphericalMapping.grid_directions for C cameras at once: ranges (C, 2) float64 -> unit camera-frame
    directions of the sphere-grid cell centres (C, Hs, Ws, 3) float64, on the ranges' device."""
    hs, ws = sphere_hw
    dev = h_range.device
    u = (torch.arange(ws, dtype=torch.float64, device=dev) + 0.5) / ws  # (Ws,)
    w = (torch.arange(hs, dtype=torch.float64, device=dev) + 0.5) / hs  # (Hs,)
    h = h_range[:, :1] + u * (h_range[:, 1:] - h_range[:, :1])  # (C, Ws)
    v = v_range[:, :1] + w * (v_range[:, 1:] - v_range[:, :1])  # (C, Hs)
    hh = torch.deg2rad(180.0 - h).unsqueeze(1)  # (C, 1, Ws): varies along the columns
    vv = torch.deg2rad(v).unsqueeze(2)  # (C, Hs, 1): varies along the rows
    # invert: atan2(z, x) = 180 - h, arccos(-y) = v  ->  y = -cos v, (x, z) = sin v (cos a, sin a)
    s = torch.sin(vv)
    shape = (h_range.shape[0], hs, ws)
    return torch.stack([(s * torch.cos(hh)).expand(shape), (-torch.cos(vv)).expand(shape),
                        (s * torch.sin(hh)).expand(shape)], dim=-1)


@dataclass(eq=False)
class SphereGeometry:
    """The camera-only part of a sphere-map build, worked out once for B x N cameras and shared by every
    feature map built on them (the NeRF branch's levels): intrinsics, angular ranges and the grid scales.

    k (B·N, 3, 3) float64 intrinsics on the features' device; h_range, v_range (B·N, 2) float64 degrees;
    scale (sv, sh): the largest ratio of the extended to the image field of view over the cameras (host
    floats: they set the map size, so ``from_cameras`` reads them back, together with the pinhole check,
    in its one host read). The per-size sampling grids are cached on the object (``sampling_grid``), so
    two maps of the same size on the same geometry share one grid and are bit-identical to separate builds.
    """

    cameras: tuple[int, int]
    """(B, N)."""
    image_hw: tuple[int, int]
    """Padded network input size (H, W) the intrinsics refer to."""
    margin_deg: tuple[float, float]
    """(vertical, horizontal) degrees added on each side of every camera's field of view."""
    k: Tensor
    h_range: Tensor
    v_range: Tensor
    scale: tuple[float, float]
    _grids: dict = field(default_factory=dict, repr=False)
    _taps: dict = field(default_factory=dict, repr=False)

    @classmethod
    def from_cameras(cls, cam2img: Tensor, image_hw: tuple[int, int], margin_deg: tuple[float, float] = (8.0, 20.0),
                     device: torch.device | str | None = None) -> "SphereGeometry":
        """cam2img (B, N, 4, 4) pinhole intrinsics [[K, 0], [0, 1]] of the padded input image_hw = (H, W),
        computed on ``device`` (default cam2img's). One host read (the pinhole check and the scales)."""
        if cam2img.ndim != 4 or cam2img.shape[-2:] != (4, 4):
            raise ValueError(f"SphereGeometry: cam2img must be (B, N, 4, 4), got {tuple(cam2img.shape)}")
        b, n = (int(v) for v in cam2img.shape[:2])
        if b * n == 0:
            raise ValueError(f"SphereGeometry: cam2img {tuple(cam2img.shape)} holds no camera")
        img_h, img_w = (int(v) for v in image_hw)
        if img_h < 1 or img_w < 1:
            raise ValueError(f"SphereGeometry: bad image_hw {image_hw}, expected (H, W) >= 1")
        margin = (float(margin_deg[0]), float(margin_deg[1]))
        device = cam2img.device if device is None else torch.device(device)
        k = cam2img[..., :3, :3].detach().reshape(b * n, 3, 3).to(device, torch.float64)  # (B, N, 3, 3) -> (B·N, 3, 3)
        h_rng, v_rng = sphere_ranges(k, (img_h, img_w), margin)  # (B·N, 2) each, float64
        v_span, h_span = v_rng[:, 1] - v_rng[:, 0], h_rng[:, 1] - h_rng[:, 0]
        sv_all, sh_all = v_span / (v_span - 2 * margin[0]), h_span / (h_span - 2 * margin[1])  # (B·N,)
        # the one host read: the pinhole check and the grid scales (they set the map size)
        trans, bottom, third, sv, sh = torch.cat([pinhole_errors(cam2img).to(device), sv_all.amax().view(1),
                                                  sh_all.amax().view(1)]).tolist()
        _raise_if_not_pinhole([trans, bottom, third], "SphericalFeatures")
        return cls(cameras=(b, n), image_hw=(img_h, img_w), margin_deg=margin, k=k, h_range=h_rng, v_range=v_rng,
                   scale=(float(sv), float(sh)))

    @property
    def device(self) -> torch.device:
        return self.k.device

    def map_size(self, feat_hw: tuple[int, int]) -> tuple[int, int]:
        """(Hs, Ws) = (round(h * sv), round(w * sh)) of a sphere map for (h, w) feature maps (at least 1).

        Raises when sv * sh > MAX_SPHERE_SCALE: a K that does not fit the image (wrong units) would make
        the map, and its memory, grow without bound."""
        h, w = (int(v) for v in feat_hw)
        sv, sh = self.scale
        if sv * sh > MAX_SPHERE_SCALE:
            margin_v, margin_h = self.margin_deg
            fov_h = (self.h_range[:, 1] - self.h_range[:, 0] - 2 * margin_h).tolist()  # error path only
            fov_v = (self.v_range[:, 1] - self.v_range[:, 0] - 2 * margin_v).tolist()
            i = min(range(len(fov_h)), key=lambda j: fov_h[j] * fov_v[j])
            fx, fy = self.k[i, 0, 0].item(), self.k[i, 1, 1].item()
            n = self.cameras[1]
            raise ValueError(
                f"SphericalFeatures: camera {i % n} of sample {i // n} sees only {fov_h[i]:.3g} x {fov_v[i]:.3g} "
                f"degrees (fx = {fx:.4g}, fy = {fy:.4g} for a {self.image_hw[1]}x{self.image_hw[0]} input): the "
                f"spherical grid would be {sv * sh:.0f} x the feature map (at most {MAX_SPHERE_SCALE}); "
                "K is in the wrong units or does not belong to the image"
            )
        return max(1, round(h * sv)), max(1, round(w * sh))

    def sampling_grid(self, sphere_hw: tuple[int, int], dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """grid_sample coordinates of the sphere cells in the feature maps and their validity, for a map of
        size sphere_hw = (Hs, Ws): grid (B·N, Hs, Ws, 2) ``dtype`` (normalised, align_corners=False;
        _OUTSIDE behind the camera), valid (B·N, Hs, Ws) bool (the cell's direction hits the image).
        Made once per (size, dtype) and cached on this geometry."""
        hs, ws = (int(v) for v in sphere_hw)
        if hs < 1 or ws < 1:
            raise ValueError(f"SphereGeometry: sphere_hw must be (Hs, Ws) >= 1, got {sphere_hw}")
        key = (hs, ws, dtype)
        if key not in self._grids:
            img_h, img_w = self.image_hw
            dirs = sphere_directions(self.h_range, self.v_range, (hs, ws))  # (B·N, Hs, Ws, 3) f64
            pix = torch.einsum("cij,cyxj->cyxi", self.k, dirs)
            depth = pix[..., 2]
            ok = depth > 1e-9
            uv = pix[..., :2] / torch.where(ok, depth, torch.ones_like(depth)).unsqueeze(-1)
            u, v = uv[..., 0], uv[..., 1]
            valid = ok & (u >= 0) & (u <= img_w) & (v >= 0) & (v <= img_h)
            grid = torch.stack([2.0 * u / img_w - 1.0, 2.0 * v / img_h - 1.0], dim=-1)
            grid = torch.where(ok.unsqueeze(-1), grid, torch.full_like(grid, _OUTSIDE)).to(dtype)
            self._grids[key] = (grid, valid)
        return self._grids[key]

    def sampling_taps(self, sphere_hw: tuple[int, int], feat_hw: tuple[int, int],
                      dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """The 4 bilinear taps with which ``F.grid_sample(bilinear, zeros, align_corners=False)`` reads a
        (h, w) = feat_hw feature map at :meth:`sampling_grid`'s ``dtype`` points, times each cell's validity:
        index (B·N, Hs·Ws, 4) int64, rows of that camera's (h·w, C) channels-last map (clamped into it);
        weight (B·N, Hs·Ws, 4) ``dtype``, 0 for a tap outside the map and for an invalid cell. Cached."""
        hs, ws = (int(v) for v in sphere_hw)
        h, w = (int(v) for v in feat_hw)
        key = (hs, ws, h, w, dtype)
        if key not in self._taps:
            grid, valid = self.sampling_grid((hs, ws), dtype)
            grid = grid.reshape(grid.shape[0], hs * ws, 2)
            px = ((grid[..., 0] + 1) * w - 1) / 2  # grid_sample's unnormalisation (align_corners=False)
            py = ((grid[..., 1] + 1) * h - 1) / 2
            index, weight = bilinear_taps(py, px, h, w)  # (B·N, Hs·Ws, 4)
            self._taps[key] = (index, weight * valid.reshape(-1, hs * ws, 1))
        return self._taps[key]

    def check_matches(self, b: int, n: int, image_hw: tuple[int, int], margin_deg: tuple[float, float],
                      device: torch.device, where: str) -> None:
        """Raise unless this geometry was made for (b, n) cameras, image_hw, margin_deg, on device."""
        want = ((int(b), int(n)), (int(image_hw[0]), int(image_hw[1])), (float(margin_deg[0]), float(margin_deg[1])))
        have = (self.cameras, self.image_hw, self.margin_deg)
        if want != have or self.device != torch.device(device):
            raise ValueError(f"{where}: the sphere geometry is for cameras {have[0]}, image {have[1]}, margin "
                             f"{have[2]} on {self.device}; expected {want[0]}, {want[1]}, {want[2]} on {device}")


@dataclass
class SphericalFeatures:
    """Sphere feature maps of B x N cameras and their angular ranges.

    maps (B, N, C + 1, Hs, Ws): resampled features, last channel = validity (1 = inside the image); ``build``
    stores them channels-last (strides of a (B, N, Hs, Ws, C + 1) tensor), any layout is accepted; float32
    (or the features' float64), except without autograd from bf16 / fp16 features: then in that dtype;
    h_range, v_range (B, N, 2): degrees covered by the map (SphericalMapping convention).
    """

    maps: Tensor
    h_range: Tensor
    v_range: Tensor
    depth: "CameraDepth | None" = None
    """The depth cue's distributions of the same cameras, which the NeRF field also reads at each point
    (``model.nerf.depth_prior``; ``hybridocc.model.transformer.depth_cue.CameraDepth``), else None."""

    # --------------------------------------------------------------------------- building
    @classmethod
    def build(
        cls,
        feats: Tensor,
        cam2img: Tensor,
        image_hw: tuple[int, int],
        margin_deg: tuple[float, float] = (8.0, 20.0),
        sphere_hw: tuple[int, int] | None = None,
        geometry: SphereGeometry | None = None,
    ) -> "SphericalFeatures":
        """feats (B, N, C, h, w) on the padded input of size image_hw = (H, W); cam2img (B, N, 4, 4).

        geometry: ``SphereGeometry.from_cameras(cam2img, image_hw, margin_deg, feats.device)`` worked out
        before (shared by several feature maps on the same cameras: no host read here then); None = made
        here (one host read). The maps are the same either way, bit for bit."""
        if feats.ndim != 5:
            raise ValueError(f"SphericalFeatures: feats must be (B, N, C, h, w), got {tuple(feats.shape)}")
        b, n, c, h, w = feats.shape
        if cam2img.shape != (b, n, 4, 4):
            raise ValueError(f"SphericalFeatures: cam2img must be ({b}, {n}, 4, 4), got {tuple(cam2img.shape)}")
        if b * n == 0:
            raise ValueError(f"SphericalFeatures: feats {tuple(feats.shape)} hold no camera")
        if geometry is None:
            geometry = SphereGeometry.from_cameras(cam2img, image_hw, margin_deg, feats.device)
        else:
            geometry.check_matches(b, n, image_hw, margin_deg, feats.device, "SphericalFeatures")
        hs, ws = geometry.map_size((h, w)) if sphere_hw is None else (int(v) for v in sphere_hw)
        # Resample in float32 at least: a bf16/fp16 sampling grid would be off by a fraction of a pixel.
        dtype = torch.float32 if feats.dtype in (torch.float16, torch.bfloat16) else feats.dtype
        _, valid = geometry.sampling_grid((hs, ws), dtype)  # validity (B·N, Hs, Ws)
        flat = feats.reshape(b * n, c, h, w)  # (B, N, C, h, w) -> (B·N, C, h, w)
        validity = valid.to(dtype).unsqueeze(1)  # (BN, 1, Hs, Ws)
        # Channels-last storage (the maps' values are the same in any layout): the sphere U-Net's convolutions
        # run faster on it, and ``table`` is then a view instead of a copy of the maps.
        index, weight = geometry.sampling_taps((hs, ws), (h, w), dtype)  # (B·N, Hs·Ws, 4) each
        if torch.is_grad_enabled() and feats.requires_grad:
            # grid_sample's bilinear read as one embedding_bag over every camera's channels-last rows (the
            # camera's rows offset into one table; validity folded into the weights); its backward is a weighted
            # index_add into the table's rows. Same values as F.grid_sample(bilinear, zeros, align_corners=False)
            # times validity, and the same feature gradients (tests). nuScenes V4 (6 x 256 x 120x200 -> 166x324,
            # 2 threads, alternated with grid_sample): forward 0.29-0.31 -> 0.08-0.09 s, backward 1.1-1.25 ->
            # 0.20-0.22 s; at the demo's size (64 channels) a whole training step does not change measurably.
            table = flat.to(dtype).permute(0, 2, 3, 1).reshape(b * n * h * w, c)  # (B·N, C, h, w) -> (B·N·h·w, C)
            offset = torch.arange(b * n, device=index.device).mul_(h * w).view(b * n, 1, 1)
            rows = F.embedding_bag((index + offset).view(-1, 4), table, per_sample_weights=weight.view(-1, 4),
                                   mode="sum")  # (B·N·Hs·Ws, C)
            # (B·N, Hs, Ws, C) + (B·N, Hs, Ws, 1) -> (B·N, Hs, Ws, C+1)
            cells = torch.cat([rows.view(b * n, hs, ws, c), validity.permute(0, 2, 3, 1)], dim=-1)
        else:
            # without autograd one camera at a time into the (B·N, Hs, Ws, C+1) result: the temporaries (the
            # float32 channels-last copy of the features, the resampled map) are one camera's, not B·N cameras'.
            # The resampling is grid_sample's bilinear read as one embedding_bag over the channels-last rows
            # (4 weighted taps per cell, validity folded into the weights): contiguous C-channel rows instead of
            # grid_sample's per-channel loop; C 256, 120x200 -> 166x324: 159 -> 60 ms per camera here.
            # Reduced-precision features (bf16 / fp16: autocast inference) give maps in that precision, as
            # every consumer would read them (the sphere U-Net's convolutions, the field's layers): half the
            # memory, no cast per read. The taps' positions stay float32; only their weights are rounded
            # (relative 2^-9 in bf16, the size of the storage rounding). nuScenes V4 (6 x 166x324 x 257,
            # bf16 autocast): build 203 -> 100 ms, the U-Net over them 773 -> 628 ms.
            store = feats.dtype if feats.dtype in (torch.float16, torch.bfloat16) else dtype
            cells = torch.empty(b * n, hs, ws, c + 1, dtype=store, device=feats.device)
            cells[..., c] = validity[:, 0]
            weight = weight.to(store)
            for i in range(b * n):
                table = flat[i].to(store).permute(1, 2, 0).reshape(h * w, c).contiguous()  # (h·w, C) rows
                rows = F.embedding_bag(index[i], table, per_sample_weights=weight[i], mode="sum")  # (Hs·Ws, C)
                cells[i, :, :, :c].copy_(rows.view(hs, ws, c))
                del rows
        maps = cells.permute(0, 3, 1, 2).reshape(b, n, c + 1, hs, ws)  # -> (B·N, C+1, Hs, Ws) -> (B, N, C+1, Hs, Ws)
        h_range = geometry.h_range.to(torch.float32).reshape(b, n, 2)  # (B·N, 2) -> (B, N, 2)
        v_range = geometry.v_range.to(torch.float32).reshape(b, n, 2)  # (B·N, 2) -> (B, N, 2)
        return cls(maps=maps, h_range=h_range, v_range=v_range)

    # ------------------------------------------------------------------------- properties
    @functools.cached_property
    def table(self) -> Tensor:
        """The maps channels-last for gathers: (B * N * Hs * Ws, C + 1), made once; a view of the maps when
        they are stored channels-last (as ``build`` and the sphere U-Net make them), else a copy."""
        b, n, cc, hs, ws = self.maps.shape
        return self.maps.permute(0, 1, 3, 4, 2).reshape(b * n * hs * ws, cc)  # (B, N, C', Hs, Ws) -> (B·N·Hs·Ws, C')

    @property
    def num_channels(self) -> int:
        """C + 1 (features and the validity channel)."""
        return int(self.maps.shape[2])

    @property
    def sphere_hw(self) -> tuple[int, int]:
        return int(self.maps.shape[-2]), int(self.maps.shape[-1])

    # ------------------------------------------------------------------------ angle -> unit
    @staticmethod
    def _unit(points: Tensor, h_range: Tensor, v_range: Tensor) -> tuple[Tensor, Tensor]:
        """SphericalMapping.to_unit with per-point ranges: points (..., 3), ranges (..., 2)."""
        h, v = direction_angles(points.float())
        u = (h - h_range[..., 0]) / (h_range[..., 1] - h_range[..., 0])
        w = (v - v_range[..., 0]) / (v_range[..., 1] - v_range[..., 0])
        uv = torch.stack([u, w], dim=-1)
        inside = (uv >= 0).all(-1) & (uv <= 1).all(-1) & (points[..., 2] > 0)
        return torch.where(inside.unsqueeze(-1), uv, torch.zeros_like(uv)), inside

    def to_unit(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """points (B, N, P, 3) camera frame -> uv (B, N, P, 2) in [0, 1] (0 where not inside), inside (B, N, P)."""
        b, n = self.maps.shape[:2]
        if points.ndim != 4 or points.shape[:2] != (b, n) or points.shape[-1] != 3:
            raise ValueError(f"SphericalFeatures: points must be ({b}, {n}, P, 3), got {tuple(points.shape)}")
        return self._unit(points, self.h_range.unsqueeze(2), self.v_range.unsqueeze(2))

    def to_unit_flat(self, camera: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        """camera (M,) long flat index b * N + n, points (M, 3) -> uv (M, 2), inside (M,)."""
        b, n = self.maps.shape[:2]
        if points.ndim != 2 or points.shape[-1] != 3 or camera.shape != points.shape[:1]:
            raise ValueError(
                f"SphericalFeatures: need camera (M,) and points (M, 3), got {tuple(camera.shape)}, {tuple(points.shape)}"
            )
        return self._unit(points, self.h_range.reshape(b * n, 2)[camera], self.v_range.reshape(b * n, 2)[camera])  # (B, N, 2) -> (B·N, 2) -> (P, 2)

    # ----------------------------------------------------------------------------- lookup
    def lookup(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """points (B, N, P, 3) in each camera's frame -> (features (B, N, P, C + 1), inside (B, N, P)).

        Bilinear (grid_sample, align_corners=False) on each camera's own sphere map; points behind the
        camera or outside the extended field of view get zeros and inside = False."""
        uv, inside = self.to_unit(points)
        b, n, cc, hs, ws = self.maps.shape
        dtype = torch.promote_types(self.maps.dtype, torch.float32)  # no bf16 / fp16 sampling grid
        grid = (2.0 * uv - 1.0).to(dtype).reshape(b * n, 1, -1, 2)  # (B, N, P, 2) -> (B·N, 1, P, 2)
        maps = self.maps.reshape(b * n, cc, hs, ws).to(dtype)  # (B, N, C', Hs, Ws) -> (B·N, C', Hs, Ws)
        out = F.grid_sample(maps, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        out = out.reshape(b, n, cc, -1).permute(0, 1, 3, 2)  # (B·N, C', 1, P) -> (B, N, C', P) -> (B, N, P, C')
        return out * inside.unsqueeze(-1).to(out.dtype), inside

    def lookup_flat(self, camera: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        """Gather-based lookup of M (camera, point) pairs: camera (M,) long flat index b * N + n,
        points (M, 3) in that camera's frame -> (features (M, C + 1) in the maps' dtype, float32 at least;
        inside (M,)). Same values as ``lookup`` (hand-written bilinear, align_corners=False, zeros outside
        the map)."""
        uv, inside = self.to_unit_flat(camera, points)
        b, n, cc, hs, ws = self.maps.shape
        table = self.table
        # weights and sum at least in float32 (maps stored in bf16 / fp16: the taps are read in that precision)
        acc = torch.promote_types(table.dtype, torch.float32)
        index, weight = bilinear_taps(uv[:, 1] * hs - 0.5, uv[:, 0] * ws - 0.5, hs, ws)  # (M, 4) rows of one map
        rows = camera.unsqueeze(1) * (hs * ws) + index  # (M, 4) rows of the (B·N·Hs·Ws, C') table
        weight = (weight * inside.unsqueeze(1)).to(acc)
        out = torch.zeros(points.shape[0], cc, dtype=acc, device=table.device)
        for k in range(4):  # one (M, C') gather per corner: no (M, 4, C') intermediate
            out = out + table.index_select(0, rows[:, k]).to(acc) * weight[:, k:k + 1]
        return out, inside
