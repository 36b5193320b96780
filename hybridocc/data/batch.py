"""Typed containers for samples and batches (no meta dicts)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import torch
from torch import Tensor

CAMERA_ORDER = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")


@dataclass
class SampleMeta:
    """What identifies a sample and where it came from."""

    token: str
    """Sample token (nuScenes) or sequence/frame id."""
    image_paths: list[str] = field(default_factory=list)
    """One path per camera, in camera order."""
    lidar_path: str = ""
    occ_path: str = ""
    """Ground-truth file (SurroundOcc .npy, Occ3D labels.npz, SemanticKITTI .label), '' if none."""
    camera_names: list[str] = field(default_factory=list)
    original_hw: tuple[int, int] = (0, 0)
    """Image size on disk (H, W) before resize/crop/pad."""


@dataclass
class OccBatch:
    """One collated batch. B = batch size, N = cameras, (H, W) = padded network input size.

    lidar2img maps points of the occupancy grid's frame to input pixels; for Occ3D (ego-frame grid) the
    dataset composes ego->lidar into it, and into lidar2cam, so every consumer sees one grid frame.
    """

    images: Tensor
    """(B, N, 3, H, W) float32, normalised."""
    lidar2img: Tensor
    """(B, N, 4, 4) float32: grid frame -> input pixels (u*d, v*d, d, 1)."""
    cam2img: Tensor
    """(B, N, 4, 4) float32: camera frame -> input pixels (intrinsics after augmentation)."""
    lidar2cam: Tensor
    """(B, N, 4, 4) float32: grid frame -> camera frame (OpenCV: x right, y down, z forward)."""
    image_hw: tuple[int, int]
    """Padded input size (H, W); uv are normalised by it."""
    depth: Tensor
    """(B, N, H, W) float32 sparse LiDAR z-depth at input pixels, 0 where no point."""
    voxels: Tensor | None = None
    """(B, X, Y, Z) int64 labels, 0 = empty, 255 = ignore; None at pure inference."""
    mask_camera: Tensor | None = None
    """(B, X, Y, Z) bool Occ3D camera-visibility mask, None if the dataset has none."""
    meta: list[SampleMeta] = field(default_factory=list)

    @property
    def batch_size(self) -> int:
        return int(self.images.shape[0])

    @property
    def num_cameras(self) -> int:
        return int(self.images.shape[1])

    def to(self, device: torch.device | str, non_blocking: bool = False) -> "OccBatch":
        moved = {}
        for f in fields(self):
            v = getattr(self, f.name)
            moved[f.name] = v.to(device, non_blocking=non_blocking) if isinstance(v, Tensor) else v
        return replace(self, **moved)


@dataclass
class Sample:
    """One un-collated sample as datasets return it (same fields as OccBatch without B)."""

    images: Tensor  # (N, 3, H, W)
    lidar2img: Tensor  # (N, 4, 4)
    cam2img: Tensor  # (N, 4, 4)
    lidar2cam: Tensor  # (N, 4, 4)
    depth: Tensor  # (N, H, W)
    voxels: Tensor | None
    mask_camera: Tensor | None
    meta: SampleMeta


def collate(samples: list[Sample]) -> OccBatch:
    """Stack samples into an OccBatch. All samples must share camera count and padded size."""
    if not samples:
        raise ValueError("collate: empty list of samples")
    shapes = {tuple(s.images.shape) for s in samples}
    if len(shapes) != 1:
        raise ValueError(f"collate: samples have different image tensor shapes {sorted(shapes)}")

    def stack_opt(name: str) -> Tensor | None:
        vals = [getattr(s, name) for s in samples]
        if all(v is None for v in vals):
            return None
        if any(v is None for v in vals):
            raise ValueError(f"collate: field '{name}' is missing in some samples only")
        return torch.stack(vals)

    h, w = samples[0].images.shape[-2:]
    return OccBatch(
        images=torch.stack([s.images for s in samples]),
        lidar2img=torch.stack([s.lidar2img for s in samples]),
        cam2img=torch.stack([s.cam2img for s in samples]),
        lidar2cam=torch.stack([s.lidar2cam for s in samples]),
        image_hw=(int(h), int(w)),
        depth=torch.stack([s.depth for s in samples]),
        voxels=stack_opt("voxels"),
        mask_camera=stack_opt("mask_camera"),
        meta=[s.meta for s in samples],
    )
