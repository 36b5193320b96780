"""Typed containers for samples and batches (no meta dicts)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import torch
from torch import Tensor

from hybridocc.geometry import CameraViews
from hybridocc.geometry.labels import label_pyramid

CAMERA_ORDER = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
NUM_LEVELS = 4
"""Levels of the model's volume pyramid (V1..V4, coarse -> fine): the label pyramid has as many."""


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
    num_lidar_points: int = -1
    """Points in the sample's LiDAR sweep (0 = empty sweep: no depth supervision; -1 = LiDAR not loaded)."""


@dataclass
class OccBatch:
    """One collated batch. B = batch size, N = cameras, (H, W) = padded network input size.

    ``views`` maps points of the occupancy grid's frame into the cameras; for Occ3D (ego-frame grid)
    the dataset composes ego->lidar into its matrices, so every consumer sees one grid frame.
    """

    images: Tensor
    """(B, N, 3, H, W) float32, normalised."""
    views: CameraViews
    """grid2img, grid2cam, cam2img (B, N, 4, 4) and image_hw of the augmented input."""
    depth: Tensor
    """(B, N, H, W) float32 sparse LiDAR z-depth at input pixels, 0 where no point."""
    voxels: Tensor | None = None
    """(B, X, Y, Z) int64 labels, 0 = empty, 255 = ignore; None at pure inference."""
    labels: list[Tensor] | None = None
    """Label pyramid V1..V4 (coarse -> fine), ``geometry.labels.label_pyramid(voxels)``: built once in ``collate``
    (or by whoever builds the batch), read by the model (branch targets) and the criterion; labels[-1]
    equals voxels. None without voxels (or on a grid 2^(L-1) does not divide)."""
    mask_camera: Tensor | None = None
    """(B, X, Y, Z) bool Occ3D camera-visibility mask, None if the dataset has none."""
    meta: list[SampleMeta] = field(default_factory=list)

    @property
    def batch_size(self) -> int:
        return int(self.images.shape[0])

    @property
    def num_cameras(self) -> int:
        return int(self.images.shape[1])

    @property
    def image_hw(self) -> tuple[int, int]:
        """Padded input size (H, W) (= views.image_hw)."""
        return self.views.image_hw

    def to(self, device: torch.device | str, non_blocking: bool = False) -> "OccBatch":
        moved = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, (Tensor, CameraViews)):
                v = v.to(device, non_blocking=non_blocking)
            elif f.name == "labels" and v is not None:
                v = [t.to(device, non_blocking=non_blocking) for t in v]
            moved[f.name] = v
        return replace(self, **moved)


@dataclass
class Sample:
    """One un-collated sample as datasets return it (same fields as OccBatch without B)."""

    images: Tensor  # (N, 3, H, W)
    grid2img: Tensor  # (N, 4, 4) grid frame -> input pixels
    cam2img: Tensor  # (N, 4, 4)
    grid2cam: Tensor  # (N, 4, 4) grid frame -> camera frame
    depth: Tensor  # (N, H, W)
    voxels: Tensor | None
    mask_camera: Tensor | None
    meta: SampleMeta
    camera_ids: Tensor | None = None  # (N,) int64 trained camera of each view (CameraViews.camera_ids); None = n-th


def collate(samples: list[Sample], num_levels: int = NUM_LEVELS) -> OccBatch:
    """Stack samples into an OccBatch and build its label pyramid (``num_levels`` levels). All samples
    must share camera count and padded size."""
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
    views = CameraViews(
        grid2img=torch.stack([s.grid2img for s in samples]),
        grid2cam=torch.stack([s.grid2cam for s in samples]),
        cam2img=torch.stack([s.cam2img for s in samples]),
        image_hw=(int(h), int(w)),
        camera_ids=stack_opt("camera_ids"),
    )
    voxels = stack_opt("voxels")
    return OccBatch(
        images=torch.stack([s.images for s in samples]),
        views=views,
        depth=torch.stack([s.depth for s in samples]),
        voxels=voxels,
        labels=_pyramid(voxels, num_levels),
        mask_camera=stack_opt("mask_camera"),
        meta=[s.meta for s in samples],
    )


def _pyramid(voxels: Tensor | None, num_levels: int) -> list[Tensor] | None:
    """The label pyramid, or None without voxels or on a grid that 2^(num_levels-1) does not divide (no
    model can be built on it; the dataset tests use such grids)."""
    if voxels is None or any(int(s) % 2 ** (num_levels - 1) for s in voxels.shape[1:]):
        return None
    return label_pyramid(voxels, num_levels)
