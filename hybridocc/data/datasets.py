"""Datasets returning :class:`hybridocc.data.batch.Sample` and their builder (the DataLoaders are in
:mod:`hybridocc.engine.loader`).

- :class:`NuScenesOccDataset`: nuScenes infos (legacy or mmdet3d v1 pkl; the synthetic benchmark uses
  the legacy layout) + SurroundOcc ``.npy`` GT. Grid frame = LiDAR (LIDAR_TOP).
- :class:`Occ3DDataset`: the same infos + Occ3D ``labels.npz``. Grid frame = ego, so the Sample's
  ``grid2cam`` / ``grid2img`` have ``ego2lidar`` composed in; LiDAR depth is computed with the LiDAR
  points and the LiDAR-frame matrices (same cameras, so the depth maps are the same).
- :class:`SemanticKittiDataset`: monocular cam2, velodyne frame, packed SSC voxels.

Per-sample randomness (photometric jitter, flips) comes from a ``np.random.Generator`` seeded by
``(seed, epoch, index)``; call ``set_epoch`` before each epoch. The
result of ``dataset[i]`` therefore depends only on (seed, epoch, i): reproducible and resumable.
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from hybridocc.data.augment import prepare_image, sample_photometric
from hybridocc.data.batch import Sample, SampleMeta
from hybridocc.data.formats import (
    FormatError,
    SampleRecord,
    cam2_intrinsics,
    check_intrinsics,
    ego2lidar_from_lidar2ego,
    load_infos_with_metadata,
    occ3d_to_model,
    read_calib,
    read_image_rgb,
    read_label_volume,
    read_lidar_bin,
    read_occ3d_annotations,
    read_occ3d_npz,
    read_surroundocc_npy,
    velo2cam2_matrix,
)
from hybridocc.data.lidar_depth import lidar_depth_maps
from hybridocc.limits import short_repr

IGNORE_LABEL = 255
KITTI_TRAIN_SEQUENCES = ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10")
KITTI_VAL_SEQUENCES = ("08",)
KITTI_CROP = (0, 0, 370, 1220)
"""(top, left, height, width): MonoScene's top-left 370 x 1220 crop of image_2."""
KITTI_CAMERA = "CAM2"
NUSCENES_LIDAR_DIMS = 5
"""float32 features per point of a nuScenes ``.pcd.bin``: x, y, z, intensity, ring."""
KITTI_LIDAR_DIMS = 4
"""float32 features per point of a KITTI ``velodyne/*.bin``: x, y, z, remission."""
IMAGENET_MEAN = (123.675, 116.28, 103.53)
IMAGENET_STD = (58.395, 57.12, 57.375)
"""RGB 0..255 normalisation of the ImageNet-trained encoders (the Occ3D and SemanticKITTI defaults)."""

_EMPTY_LIDAR_WARNED = False

_NO_GT_HINT = "inference-only data use check-data --no-gt, or predict (eval and train need the ground truth)"
"""What a missing ground truth message suggests (the CLI's ways to read data without GT)."""


def _warn_empty_lidar(message: str) -> None:
    """Warn about an empty LiDAR sweep once per process (the count travels in SampleMeta.num_lidar_points)."""
    global _EMPTY_LIDAR_WARNED
    if not _EMPTY_LIDAR_WARNED:
        _EMPTY_LIDAR_WARNED = True
        warnings.warn(f"{message} (warned once; count samples with SampleMeta.num_lidar_points == 0)", stacklevel=3)


def count_empty_lidar(metas) -> int:
    """Samples of a batch (``batch.meta``: list of SampleMeta) whose LiDAR sweep had no point."""
    return sum(1 for m in metas if getattr(m, "num_lidar_points", -1) == 0)


def sample_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The generator of one sample's augmentation, a pure function of (seed, epoch, index)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(epoch), int(index)])))


class _CameraDataset(Dataset):
    """Shared image/depth pipeline. Subclasses implement ``__len__`` and ``__getitem__``.

    The constructor takes the options of every camera dataset: those without a default here differ by dataset;
    the others default alike for all, and a subclass passes them on (``**options``)."""

    resize_mode = "stretch"
    """How images reach image_hw (:func:`hybridocc.data.augment.prepare_image`): stretch | width_crop."""

    def __init__(
        self,
        *,
        grid_shape: Sequence[int],
        num_classes: int,
        image_hw: tuple[int, int] | None,
        crop: tuple[int, int, int, int] | None,
        pad_divisor: int,
        mean: Sequence[float],
        std: Sequence[float],
        to_rgb: bool,
        photometric_aug: bool = False,
        flip_prob: float = 0.0,
        depth_max: float,
        depth_min: float = 0.1,
        train: bool = False,
        seed: int = 0,
        load_gt: bool = True,
        load_lidar: bool = True,
    ) -> None:
        if len(grid_shape) != 3 or any(int(s) < 1 for s in grid_shape):
            raise ValueError(f"grid_shape: expected 3 positive ints (X, Y, Z), got {tuple(grid_shape)}")
        if num_classes < 2:
            raise ValueError(f"num_classes: expected >= 2, got {num_classes}")
        if image_hw is not None and (len(image_hw) != 2 or min(int(v) for v in image_hw) < 1):
            raise ValueError(f"image_hw: expected None or (H, W) positive, got {image_hw}")
        if not 0.0 <= flip_prob <= 1.0:
            raise ValueError(f"flip_prob: expected a probability in [0, 1], got {flip_prob}")
        if not 0 < depth_min < depth_max:
            raise ValueError(f"depth range: expected 0 < depth_min < depth_max, got {depth_min}, {depth_max}")
        self.grid_shape = tuple(int(s) for s in grid_shape)
        self.num_classes = int(num_classes)
        self.image_hw = None if image_hw is None else (int(image_hw[0]), int(image_hw[1]))
        self.crop = None if crop is None else tuple(int(c) for c in crop)
        self.pad_divisor = int(pad_divisor)
        self.mean = tuple(float(v) for v in mean)
        self.std = tuple(float(v) for v in std)
        self.to_rgb = bool(to_rgb)
        self.photometric_aug = bool(photometric_aug) and bool(train)
        self.flip_prob = float(flip_prob) if train else 0.0
        self.depth_max = float(depth_max)
        self.depth_min = float(depth_min)
        self.train = bool(train)
        self.seed = int(seed)
        self.load_gt = bool(load_gt)
        self.load_lidar = bool(load_lidar)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation draws of this epoch (call before creating the epoch's iterator)."""
        self.epoch = int(epoch)

    def rng(self, index: int) -> np.random.Generator:
        return sample_rng(self.seed, self.epoch, index)

    # -------------------------------------------------------------------------------- pipeline
    def _views(
        self,
        token: str,
        cameras: list[tuple[str, str, np.ndarray]],
        rng: np.random.Generator,
    ) -> tuple[torch.Tensor, np.ndarray, tuple[int, int], tuple[int, int], tuple[int, int]]:
        """cameras: (name, image path, 3x3 K) per camera -> images (N, 3, Hp, Wp), cam2img (N, 4, 4)
        float64, input_hw, content_hw, original_hw (of the first camera)."""
        images, mats, sizes, originals = [], [], set(), []
        for name, path, k in cameras:
            try:
                rgb = read_image_rgb(path)
            except FileNotFoundError as err:
                raise FileNotFoundError(f"sample {token}, camera {name}: {err}") from None
            check_intrinsics(k, f"{path}: sample {token}, camera {name}: the infos' K for this image", rgb.shape[:2])
            flip = bool(rng.random() < self.flip_prob) if self.flip_prob > 0 else False
            photo = sample_photometric(rng) if self.photometric_aug else None
            out = prepare_image(
                rgb, k, crop=self.crop, resize_hw=self.image_hw, flip=flip, photometric=photo,
                mean=self.mean, std=self.std, to_rgb=self.to_rgb, pad_divisor=self.pad_divisor,
                name=f"sample {token}, camera {name} ({path})", resize_mode=self.resize_mode,
            )
            images.append(out.image)
            mats.append(out.cam2img)
            sizes.add((out.input_hw, out.content_hw))
            originals.append(rgb.shape[:2])
        if len(sizes) != 1:
            raise ValueError(
                f"sample {token}: cameras give different input sizes {sorted(sizes)}; set image_hw so all "
                "images are resized to one size"
            )
        input_hw, content_hw = sizes.pop()
        return torch.stack(images), np.stack(mats), input_hw, content_hw, tuple(int(v) for v in originals[0])

    def _depth(self, token: str, lidar_path: str, num_features: int, lidar2img: np.ndarray,
               input_hw: tuple[int, int], content_hw: tuple[int, int]) -> tuple[torch.Tensor, int]:
        """-> depth maps (N, H, W), number of LiDAR points read (-1 when LiDAR is not loaded)."""
        n = lidar2img.shape[0]
        if not self.load_lidar:
            return torch.zeros((n, *input_hw), dtype=torch.float32), -1
        if not lidar_path:
            raise FileNotFoundError(f"sample {token}: the infos give no lidar_path (pass load_lidar=False to skip depth)")
        try:
            points = read_lidar_bin(lidar_path, num_features)
        except FileNotFoundError as err:
            raise FileNotFoundError(f"sample {token}: {err}") from None
        if len(points) == 0 and self.train:
            _warn_empty_lidar(f"{lidar_path}: sample {token} has an empty LiDAR sweep: no depth supervision for it")
        depth = lidar_depth_maps(points, lidar2img, input_hw, self.depth_max, self.depth_min, valid_hw=content_hw)
        return depth, int(len(points))

    def _check_labels(self, labels: np.ndarray, token: str, path: str) -> torch.Tensor:
        if tuple(labels.shape) != self.grid_shape:
            raise ValueError(f"sample {token}: GT {path} has shape {tuple(labels.shape)}, expected {self.grid_shape}")
        bad = (labels >= self.num_classes) & (labels != IGNORE_LABEL)
        if bad.any():
            raise ValueError(
                f"sample {token}: GT {path} has label {int(labels[bad][0])} outside 0..{self.num_classes - 1} / 255"
            )
        return torch.from_numpy(labels.astype(np.int64))

    @staticmethod
    def _sample(images: torch.Tensor, cam2img: np.ndarray, grid2cam: np.ndarray, depth: torch.Tensor,
                voxels: torch.Tensor | None, mask_camera: torch.Tensor | None, meta: SampleMeta) -> Sample:
        """The Sample of prepared views: cam2img, grid2cam (N, 4, 4) float64 -> float32, grid2img = cam2img @ grid2cam."""
        return Sample(
            images=images,
            grid2img=torch.from_numpy(cam2img @ grid2cam).float(),
            cam2img=torch.from_numpy(cam2img).float(),
            grid2cam=torch.from_numpy(grid2cam).float(),
            depth=depth,
            voxels=voxels,
            mask_camera=mask_camera,
            meta=meta,
        )


# ------------------------------------------------------------------------------------- nuScenes
_CAMERA_MASK_WARNED = False


def _warn_camera_mask_once(message: str) -> None:
    """One warning per process about samples evaluated without their optional camera-visibility mask."""
    global _CAMERA_MASK_WARNED
    if not _CAMERA_MASK_WARNED:
        _CAMERA_MASK_WARNED = True
        warnings.warn(message, stacklevel=5)  # the caller of load_voxels (via _eval_camera_mask, _read_gt)


class NuScenesOccDataset(_CameraDataset):
    """nuScenes cameras + LiDAR + SurroundOcc GT (LiDAR-frame grid, [x, y, z], 0 empty, 255 ignore).

    info_path: legacy or mmdet3d-v1 infos pkl; data_root: base of the relative paths in it ('' = the
    pkl's folder rules of ``load_infos``); cameras: names in the order wanted (each sample must have
    them); image_hw: resize target (None = native); occ_root: folder of the GT files; when a record has
    no occ_path, the GT is ``<occ_root>/<lidar file name>.npy`` (or ``<occ_root>/samples/...``, the
    SurroundOcc release layout). load_gt=False: voxels None (inference on any infos). options: the other
    :class:`_CameraDataset` options (flip_prob, depth_min, load_lidar).
    """

    grid_frame = "lidar"

    def __init__(
        self,
        info_path: str | os.PathLike,
        data_root: str | os.PathLike = "",
        grid_shape: Sequence[int] = (200, 200, 16),
        num_classes: int = 17,
        cameras: Sequence[str] = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"),
        image_hw: tuple[int, int] | None = None,
        pad_divisor: int = 32,
        mean: Sequence[float] = (103.530, 116.280, 123.675),
        std: Sequence[float] = (1.0, 1.0, 1.0),
        to_rgb: bool = False,
        photometric_aug: bool = False,
        depth_max: float = 60.0,
        train: bool = False,
        occ_root: str | os.PathLike = "",
        max_samples: int = 0,
        seed: int = 0,
        load_gt: bool = True,
        *,
        lidar_dims: int = 0,
        fix_v1_lidar2cam: bool = False,
        grid_range: tuple[Sequence[float], Sequence[float]] | None = None,
        resize_mode: str = "stretch",
        camera_mask_root: str | os.PathLike = "",
        **options,
    ) -> None:
        super().__init__(
            grid_shape=grid_shape, num_classes=num_classes, image_hw=image_hw, crop=None, pad_divisor=pad_divisor,
            mean=mean, std=std, to_rgb=to_rgb, photometric_aug=photometric_aug, depth_max=depth_max, train=train,
            seed=seed, load_gt=load_gt, **options,
        )
        if resize_mode not in ("stretch", "width_crop"):
            raise ValueError(f"resize_mode: expected 'stretch' or 'width_crop', got {resize_mode!r}")
        self.resize_mode = resize_mode
        self.camera_mask_root = str(camera_mask_root) if camera_mask_root else ""
        """Evaluation only: folder of ``<token>/labels.npz`` whose ``mask_camera`` becomes Sample.mask_camera
        (the synthetic benchmark's ray-cast camera visibility, for the visible / occluded metrics)."""
        self.info_path = str(info_path)
        self.occ_root = str(occ_root) if occ_root else ""
        if int(lidar_dims) < 0 or 0 < int(lidar_dims) < 3:
            raise ValueError(f"lidar_dims: expected 0 (the infos' num_pts_feats, else 5) or >= 3, got {lidar_dims}")
        self.lidar_dims = int(lidar_dims)
        records, self.metadata = self._read_index(info_path, data_root, fix_v1_lidar2cam)
        self._check_metadata_grid(grid_range)
        for rec in records:
            if self.lidar_dims and rec.lidar_dims and rec.lidar_dims != self.lidar_dims:
                raise FormatError(
                    f"{info_path}: sample {rec.token}: lidar_points.num_pts_feats = {rec.lidar_dims} but the config "
                    f"has data.lidar_dims = {self.lidar_dims} float32 features per LiDAR point"
                )
        if max_samples < 0:
            raise ValueError(f"max_samples: expected >= 0, got {max_samples}")
        if max_samples:
            records = records[:max_samples]
        if not records:
            raise ValueError(f"{info_path}: the infos hold no samples")
        self.cameras = tuple(str(c) for c in cameras)
        if not self.cameras:
            raise ValueError("cameras: expected at least one camera name")
        for rec in records:
            missing = [c for c in self.cameras if c not in rec.camera_names]
            if missing:
                raise ValueError(
                    f"{info_path}: sample {rec.token} lacks camera(s) {missing}; it has {rec.camera_names}"
                )
        self.records: list[SampleRecord] = records

    def __len__(self) -> int:
        return len(self.records)

    def lidar_dims_of(self, rec: SampleRecord) -> int:
        """float32 features per point of a record's LiDAR file: the config's, else the infos', else 5 (nuScenes)."""
        return self.lidar_dims or rec.lidar_dims or NUSCENES_LIDAR_DIMS

    def _check_metadata_grid(self, grid_range) -> None:
        """Refuse a config grid that differs from the grid the infos' metadata says the GT was written on."""
        meta = self.metadata.get("grid")
        if not isinstance(meta, dict) or "shape" not in meta:
            return
        try:
            shape = tuple(int(v) for v in meta["shape"])
            lo = tuple(float(v) for v in meta.get("lo", ()))
            hi = tuple(float(v) for v in meta.get("hi", ()))
        except (TypeError, ValueError):
            raise FormatError(
                f"{self.info_path}: metadata 'grid' must hold numeric lo, hi, shape, got {short_repr(meta)}"
            ) from None
        wrong = shape != self.grid_shape
        if grid_range is not None and len(lo) == 3 and len(hi) == 3:
            cfg_lo, cfg_hi = (tuple(float(v) for v in x) for x in grid_range)
            wrong = wrong or not (np.allclose(lo, cfg_lo, atol=1e-4) and np.allclose(hi, cfg_hi, atol=1e-4))
        else:
            cfg_lo = cfg_hi = None
        if wrong:
            got = f"shape {list(self.grid_shape)}"
            if cfg_lo is not None:
                got += f", lo {list(cfg_lo)}, hi {list(cfg_hi)}"
            raise FormatError(
                f"{self.info_path}: the infos' metadata says the GT grid is shape {list(shape)}, lo {list(lo)}, "
                f"hi {list(hi)}, but the config grid is {got}: set data.grid to the dataset's grid "
                f"(e.g. --set data.grid.shape={list(shape)})"
            )

    def _read_index(self, info_path, data_root, fix_v1_lidar2cam: bool) -> tuple[list[SampleRecord], dict]:
        """The sample index -> (records, metadata): an infos pkl (legacy or mmdet3d v1)."""
        return load_infos_with_metadata(
            info_path, str(data_root) if data_root else None, self.occ_root or None, fix_v1_lidar2cam=fix_v1_lidar2cam
        )

    def gt_path(self, rec: SampleRecord) -> str:
        """The GT file of a record: its occ_path, else derived from occ_root and the LiDAR file name."""
        if rec.occ_path:
            return rec.occ_path
        if self.occ_root and rec.lidar_path:
            name = os.path.basename(rec.lidar_path) + ".npy"
            cands = [Path(self.occ_root) / name, Path(self.occ_root) / "samples" / name]
            return str(next((c for c in cands if c.exists()), cands[0]))
        return ""

    def _record_cameras(self, rec: SampleRecord):
        by_name = {c.name: c for c in rec.cameras}
        return [by_name[n] for n in self.cameras]

    _GT_NO_PATH = "ground-truth path (occ_path is empty and occ_root is not set); set data.occ_root, or"
    """What a record without a GT path lacks, and the fix (``... has no <this> for <how to go without GT>``)."""
    _GT_FILE = "ground-truth file"
    """The GT file's kind, in ``<kind> not found``."""

    def load_voxels(self, rec: SampleRecord) -> tuple[torch.Tensor | None, torch.Tensor | None, str]:
        """A sample's GT -> (voxel labels, camera mask or None, GT path); (None, None, path) without load_gt.
        The path checks are shared; subclasses read their format in :meth:`_read_gt`."""
        path = self.gt_path(rec)
        if not self.load_gt:
            return None, None, path
        if not path:
            raise FileNotFoundError(f"{self.info_path}: sample {rec.token} has no {self._GT_NO_PATH} for {_NO_GT_HINT}")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{self.info_path}: sample {rec.token}: {self._GT_FILE} not found: {path}")
        voxels, mask_camera = self._read_gt(rec, path)
        return voxels, mask_camera, path

    def _read_gt(self, rec: SampleRecord, path: str) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The existing GT file of a record -> (voxel labels, camera mask or None): SurroundOcc ``.npy``, and in
        evaluation the camera mask of ``camera_mask_root`` when set."""
        dense = read_surroundocc_npy(path, self.grid_shape, self.num_classes)
        mask_camera = self._eval_camera_mask(rec)
        return self._check_labels(dense, rec.token, path), mask_camera

    def _eval_camera_mask(self, rec: SampleRecord) -> torch.Tensor | None:
        """Evaluation only: the record's ``mask_camera`` from ``camera_mask_root`` (None, warned once, when absent)."""
        mask_camera = None
        if self.camera_mask_root and not self.train:
            mask_path = Path(self.camera_mask_root) / rec.token / "labels.npz" if rec.token else None
            # The camera mask only adds the visible / occluded metrics: a missing one (or one on another grid,
            # which check-data reports against the GT) leaves them undefined instead of failing the evaluation.
            if mask_path is not None and mask_path.is_file():
                try:
                    vis = read_occ3d_npz(mask_path, tuple(self.grid_shape))
                    mask_camera = torch.from_numpy(vis.mask_camera.astype(bool))
                except (ValueError, OSError) as exc:
                    _warn_camera_mask_once(f"{mask_path}: {exc}; visible / occluded metrics skipped")
            else:
                _warn_camera_mask_once(f"{self.info_path}: sample {short_repr(rec.token)}: no camera mask at {mask_path}; "
                                       "visible / occluded metrics skipped")
        return mask_camera

    def _grid_from_lidar(self, rec: SampleRecord) -> np.ndarray:
        """(4, 4) grid frame -> LiDAR frame (identity: SurroundOcc grids are in the LiDAR frame)."""
        return np.eye(4)

    def __getitem__(self, index: int) -> Sample:
        if not 0 <= index < len(self.records):
            raise IndexError(f"index {index} out of range for {len(self.records)} samples")
        rec = self.records[index]
        voxels, mask_camera, occ_path = self.load_voxels(rec)  # first: a missing GT fails before decoding
        rng = self.rng(index)
        cams = self._record_cameras(rec)
        images, cam2img, input_hw, content_hw, original_hw = self._views(
            rec.token, [(c.name, c.image_path, c.cam_intrinsic) for c in cams], rng
        )
        lidar2cam = np.stack([c.lidar2cam for c in cams])  # LiDAR -> camera
        lidar2img_lidar = cam2img @ lidar2cam
        depth, num_points = self._depth(rec.token, rec.lidar_path, self.lidar_dims_of(rec), lidar2img_lidar,
                                        input_hw, content_hw)
        grid2cam = lidar2cam @ self._grid_from_lidar(rec)
        meta = SampleMeta(token=rec.token, image_paths=[c.image_path for c in cams], lidar_path=rec.lidar_path,
                          occ_path=occ_path, camera_names=list(self.cameras), original_hw=original_hw,
                          num_lidar_points=num_points)
        return self._sample(images, cam2img, grid2cam, depth, voxels, mask_camera, meta)


class Occ3DDataset(NuScenesOccDataset):
    """nuScenes cameras + LiDAR + Occ3D ``labels.npz`` (ego-frame grid).

    Labels are mapped with ``occ3d_to_model`` (0 = free, 1..16 nuScenes classes, 17 = others);
    ``mask_camera`` is returned. The Sample's grid2cam / grid2img map EGO points
    (``lidar2cam @ ego2lidar``); the depth maps come from LiDAR-frame points and matrices.
    The GT path is the record's occ_path (Occ3D infos: ``occ_gt_path``), resolved against occ_root.
    info_path may also be the Occ3D release's own ``annotations.json`` (scenes of ``split``; GT
    ``gts/<scene>/<token>/labels.npz``; :func:`~hybridocc.data.formats.occ3d.read_occ3d_annotations`). It has
    no LiDAR, so it needs ``load_lidar=False`` (no depth supervision: NeRF branch off) or an infos pkl.
    train_mask_camera (training only): voxels outside ``mask_camera`` get the ignore label 255 in
    ``voxels``, so no loss is taken there (FB-Occ ``LoadOccupancy(ignore_nonvisible=True)``); evaluation
    targets keep every label and the metric applies the mask.
    The other arguments are :class:`NuScenesOccDataset`'s, by keyword; those listed here have Occ3D's defaults
    (18 classes, 256 x 704 ImageNet-normalised RGB, 50 m depth).
    """

    grid_frame = "ego"

    def __init__(
        self,
        info_path: str | os.PathLike,
        data_root: str | os.PathLike = "",
        *,
        num_classes: int = 18,
        image_hw: tuple[int, int] | None = (256, 704),
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        to_rgb: bool = True,
        depth_max: float = 50.0,
        train: bool = False,
        train_mask_camera: bool = True,
        split: str = "",
        **kwargs,
    ) -> None:
        self.split = split or ("train" if train else "val")
        super().__init__(info_path, data_root, num_classes=num_classes, image_hw=image_hw, mean=mean, std=std,
                         to_rgb=to_rgb, depth_max=depth_max, train=train, **kwargs)
        self.train_mask_camera = bool(train_mask_camera)
        if self.load_lidar and any(not rec.lidar_path for rec in self.records):
            raise ValueError(
                f"{info_path}: the Occ3D annotations.json index has no LiDAR sweeps, which depth supervision needs; "
                "use a BEVDet-style infos pkl (lidar_path + lidar2ego) or train without the NeRF branch "
                "(--set model.nerf.enabled=false, or an implicit branch that needs no depth)"
            )
        for rec in self.records:
            if rec.lidar2ego is None:
                raise ValueError(
                    f"{info_path}: sample {rec.token} has no lidar2ego (legacy: lidar2ego_translation/rotation, "
                    "v1: lidar_points.lidar2ego), needed for the ego-frame Occ3D grid"
                )

    def _read_index(self, info_path, data_root, fix_v1_lidar2cam: bool) -> tuple[list[SampleRecord], dict]:
        """An infos pkl, or the Occ3D release's annotations.json (``.json``: the scenes of ``self.split``)."""
        if str(info_path).endswith(".json"):
            return read_occ3d_annotations(info_path, self.split, data_root or None), {}
        return super()._read_index(info_path, data_root, fix_v1_lidar2cam)

    def gt_path(self, rec: SampleRecord) -> str:
        return rec.occ_path

    def _grid_from_lidar(self, rec: SampleRecord) -> np.ndarray:
        """(4, 4) ego -> LiDAR."""
        return ego2lidar_from_lidar2ego(rec.lidar2ego)

    _GT_NO_PATH = "Occ3D ground-truth path (occ_gt_path);"
    _GT_FILE = "Occ3D labels file"

    def _read_gt(self, rec: SampleRecord, path: str) -> tuple[torch.Tensor, torch.Tensor]:
        """An Occ3D ``labels.npz`` -> (voxel labels in the model's classes, mask_camera); in training with
        train_mask_camera, the voxels outside the mask are ignored (255)."""
        labels = read_occ3d_npz(path, self.grid_shape)
        voxels = self._check_labels(occ3d_to_model(labels.semantics), rec.token, path)
        mask_camera = torch.from_numpy(labels.mask_camera.astype(bool))
        if self.train and self.train_mask_camera:
            voxels = voxels.masked_fill(~mask_camera, IGNORE_LABEL)
        return voxels, mask_camera


class CameraRigDataset(NuScenesOccDataset):
    """One frame from a user's camera JSON (:func:`~hybridocc.data.formats.camera_rig.read_camera_rig`):
    the images, intrinsics and camera -> grid poses of any number of cameras; no LiDAR, no GT.

    The images go through the same pipeline as an infos pkl's (:meth:`_CameraDataset._views`: crop, resize
    to image_hw by ``resize_mode``, normalise, pad to ``pad_divisor``); grid2cam = inv(cam2grid), so the
    Sample's matrices map grid-frame points whatever frame the checkpoint was trained in. Cameras come in
    the order of ``camera_order`` for the names it lists (the checkpoint's ``data.cameras``), then the
    file's order for the rest; ``Sample.camera_ids`` tells the model which trained camera (embedding) each
    one is, so a subset such as [CAM_BACK] alone is seen as CAM_BACK. ``crop``: SemanticKITTI's (top, left, height, width) box, else None;
    ``rig``: the record :func:`read_camera_rig` already read from ``rig_path`` (read here when None).
    """

    grid_frame = "grid"

    def __init__(
        self,
        rig_path: str | os.PathLike,
        grid_shape: Sequence[int],
        num_classes: int,
        image_hw: tuple[int, int] | None,
        pad_divisor: int,
        mean: Sequence[float],
        std: Sequence[float],
        to_rgb: bool,
        *,
        camera_order: Sequence[str] = (),
        resize_mode: str = "stretch",
        crop: tuple[int, int, int, int] | None = None,
        rig: SampleRecord | None = None,
    ) -> None:
        from hybridocc.data.formats.camera_rig import read_camera_rig

        self._rig = rig if rig is not None else read_camera_rig(rig_path)
        names = self._rig.camera_names
        trained = [str(c) for c in camera_order]
        order = [n for n in trained if n in names] + [n for n in names if n not in trained]
        if trained and len(order) > len(trained):
            raise ValueError(f"{rig_path}: {len(order)} cameras, but the model was trained with {len(trained)} "
                             f"({', '.join(trained)}), one camera embedding each: give at most {len(trained)}")
        free = iter(i for i, n in enumerate(trained) if n not in names)
        ids = [trained.index(n) if n in trained else next(free, i) for i, n in enumerate(order)]
        self.camera_ids = torch.tensor(ids, dtype=torch.int64)
        """(N,) the trained camera (index into ``camera_order``) each view stands for: its own when the name is
        a trained one, else the first trained camera the file does not name."""
        self.camera_roles = {n: trained[i] for n, i in zip(order, ids) if trained and n not in trained}
        """{name: trained camera whose embedding it uses} for the cameras whose names the model was not trained with."""
        super().__init__(
            rig_path, "", grid_shape, num_classes, tuple(order), image_hw, pad_divisor, mean, std, to_rgb,
            False, 60.0, False, load_gt=False, load_lidar=False, resize_mode=resize_mode,
        )
        self.crop = None if crop is None else tuple(int(c) for c in crop)

    def __getitem__(self, index: int) -> Sample:
        sample = super().__getitem__(index)
        sample.camera_ids = self.camera_ids.clone()
        return sample

    def _read_index(self, info_path, data_root, fix_v1_lidar2cam: bool) -> tuple[list[SampleRecord], dict]:
        return [self._rig], {}


# -------------------------------------------------------------------------------- SemanticKITTI
def frame_ids(folder: Path, suffixes: Sequence[str]) -> set[str]:
    """The 6-digit frame ids of the files ``NNNNNN<suffix>`` in folder (one of suffixes); none if no folder."""
    if not folder.is_dir():
        return set()
    out = set()
    for p in folder.iterdir():
        m = re.fullmatch(r"(\d{6})(\.\w+)", p.name)
        if m and m.group(2) in suffixes:
            out.add(m.group(1))
    return out


class SemanticKittiDataset(_CameraDataset):
    """SemanticKITTI SSC with the left colour camera (image_2), velodyne frame, 256x256x32 at 0.2 m.

    root: the folder holding ``sequences/`` (or the ``sequences`` folder itself); sequences: ids such
    as "08"; frames: frame ids ("000000" or ints) to use in every sequence, None = every frame that has
    voxel files (``voxels/NNNNNN.{label,invalid,bin}``), or every image_2 frame if there is no voxels
    folder. calib_path: one calib.txt for all sequences, or a mapping sequence -> path; default
    ``<seq>/calib.txt`` (needs a ``Tr`` line). GT: ``voxels/NNNNNN.label`` mapped to 20 classes, 255
    where ``.invalid``; load_gt=False gives voxels None. options: the other :class:`_CameraDataset` options
    (photometric_aug, flip_prob, depth_min, train, seed, load_gt, load_lidar).
    """

    grid_frame = "velodyne"

    def __init__(
        self,
        root: str | os.PathLike,
        sequences: Sequence[str | int],
        grid_shape: Sequence[int] = (256, 256, 32),
        frames: Sequence[str | int] | None = None,
        *,
        num_classes: int = 20,
        image_hw: tuple[int, int] | None = None,
        crop: tuple[int, int, int, int] | None = KITTI_CROP,
        pad_divisor: int = 1,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        to_rgb: bool = True,
        depth_max: float = 51.2,
        max_samples: int = 0,
        calib_path: str | os.PathLike | Mapping[str, str | os.PathLike] | None = None,
        lidar_dims: int = 0,
        **options,
    ) -> None:
        super().__init__(
            grid_shape=grid_shape, num_classes=num_classes, image_hw=image_hw, crop=crop, pad_divisor=pad_divisor,
            mean=mean, std=std, to_rgb=to_rgb, depth_max=depth_max, **options,
        )
        if int(lidar_dims) < 0 or 0 < int(lidar_dims) < 3:
            raise ValueError(f"lidar_dims: expected 0 (KITTI's 4) or >= 3, got {lidar_dims}")
        self.lidar_dims = int(lidar_dims) or KITTI_LIDAR_DIMS
        base = Path(root)
        seq_root = base / "sequences" if (base / "sequences").is_dir() else base
        if not seq_root.is_dir():
            raise FileNotFoundError(f"SemanticKITTI root not found: {base}")
        self.root = seq_root
        seqs = [f"{int(s):02d}" if isinstance(s, int) or str(s).isdigit() else str(s) for s in sequences]
        if not seqs:
            raise ValueError("sequences: expected at least one sequence id")
        self.calib: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.items: list[tuple[str, str]] = []
        for seq in seqs:
            folder = seq_root / seq
            if not folder.is_dir():
                raise FileNotFoundError(f"SemanticKITTI sequence folder not found: {folder}")
            if isinstance(calib_path, Mapping):
                if seq not in calib_path:
                    raise ValueError(f"calib_path: no entry for sequence {seq} (has {sorted(calib_path)})")
                cpath = Path(calib_path[seq])
            else:
                cpath = Path(calib_path) if calib_path else folder / "calib.txt"
            calib = read_calib(cpath)
            self.calib[seq] = (cam2_intrinsics(calib), velo2cam2_matrix(calib))  # raises naming the file without Tr
            if frames is not None:
                ids = [f"{int(f):06d}" for f in frames]
            else:
                found = frame_ids(folder / "voxels", (".label", ".invalid", ".bin"))
                ids = sorted(found or frame_ids(folder / "image_2", (".png",)))
            self.items.extend((seq, f) for f in ids)
        if max_samples < 0:
            raise ValueError(f"max_samples: expected >= 0, got {max_samples}")
        if max_samples:
            self.items = self.items[:max_samples]
        if not self.items:
            raise ValueError(f"{seq_root}: no frames found in sequences {seqs}")

    def __len__(self) -> int:
        return len(self.items)

    def load_voxels(self, seq: str, frame: str) -> tuple[torch.Tensor | None, str]:
        """A frame's GT -> (voxel labels, label path); (None, path or "") without load_gt."""
        folder = self.root / seq / "voxels"
        label = folder / f"{frame}.label"
        if not self.load_gt:
            return None, str(label) if label.is_file() else ""
        token = f"{seq}/{frame}"
        if not label.is_file():
            raise FileNotFoundError(
                f"sample {token}: SemanticKITTI label volume not found: {label} (for {_NO_GT_HINT})"
            )
        invalid = folder / f"{frame}.invalid"
        if not invalid.is_file():
            raise FileNotFoundError(f"sample {token}: SemanticKITTI invalid mask not found: {invalid}")
        labels = read_label_volume(label, invalid, self.grid_shape)
        return self._check_labels(labels, token, str(label)), str(label)

    def __getitem__(self, index: int) -> Sample:
        if not 0 <= index < len(self.items):
            raise IndexError(f"index {index} out of range for {len(self.items)} samples")
        seq, frame = self.items[index]
        token = f"{seq}/{frame}"
        voxels, occ_path = self.load_voxels(seq, frame)
        k, velo2cam = self.calib[seq]
        image_path = str(self.root / seq / "image_2" / f"{frame}.png")
        lidar_path = str(self.root / seq / "velodyne" / f"{frame}.bin")
        images, cam2img, input_hw, content_hw, original_hw = self._views(
            token, [(KITTI_CAMERA, image_path, k)], self.rng(index)
        )
        lidar2cam = velo2cam[None]
        lidar2img = cam2img @ lidar2cam
        depth, num_points = self._depth(token, lidar_path, self.lidar_dims, lidar2img, input_hw, content_hw)
        meta = SampleMeta(token=token, image_paths=[image_path], lidar_path=lidar_path, occ_path=occ_path,
                          camera_names=[KITTI_CAMERA], original_hw=original_hw, num_lidar_points=num_points)
        return self._sample(images, cam2img, lidar2cam, depth, voxels, None, meta)  # grid = velodyne frame


# ------------------------------------------------------------------------------------- builders
def under_root(root: str, path: str) -> str:
    """A config path under the data root: "" stays "", an absolute path stays as it is, else root/path."""
    if not path:
        return ""
    return path if os.path.isabs(path) else os.path.join(root, path)


def config_image_args(cfg) -> dict:
    """The camera-dataset constructor arguments a config fixes (keywords): grid shape, classes, and how images
    are prepared. pad_divisor: data.pad_divisor, or (0) the encoder's largest output stride
    (hybridocc.model.build.input_pad_divisor)."""
    from hybridocc.model.build import input_pad_divisor

    d = cfg.data
    return dict(grid_shape=tuple(d.grid.shape), num_classes=d.num_classes, image_hw=d.image_hw,
                pad_divisor=input_pad_divisor(cfg), mean=tuple(d.mean), std=tuple(d.std), to_rgb=d.to_rgb)


def build_dataset(cfg, split: str, root: str | None = None, load_gt: bool = True) -> Dataset:
    """DataConfig -> dataset. cfg: hybridocc.config.Config; split 'train' | 'val'; root overrides
    cfg.data.root (the ``--data`` flag). Relative info / occ_root paths resolve against root.
    surroundocc, synthetic -> NuScenesOccDataset; occ3d -> Occ3DDataset; semantickitti ->
    SemanticKittiDataset (train sequences 00-07, 09, 10; val 08; MonoScene crop 370 x 1220)."""
    if split not in ("train", "val"):
        raise ValueError(f"split: expected 'train' or 'val', got {split!r}")
    d = cfg.data
    lidar_dims = int(getattr(d, "lidar_dims", 0))
    base = root if root else d.root
    if not base:
        raise ValueError("build_dataset: no dataset root (set data.root or pass root / --data)")
    train = split == "train"
    common = dict(
        config_image_args(cfg), photometric_aug=d.photometric_aug and train,
        depth_max=d.depth_max, train=train, max_samples=d.max_samples, seed=cfg.train.seed, load_gt=load_gt,
    )
    if d.dataset == "semantickitti":
        seqs = KITTI_TRAIN_SEQUENCES if train else KITTI_VAL_SEQUENCES
        return SemanticKittiDataset(base, seqs, lidar_dims=lidar_dims, **common)
    info = under_root(base, d.train_info if train else d.val_info)
    if not info:
        raise ValueError(f"build_dataset: data.{split}_info is empty for dataset {d.dataset!r}")
    cls = Occ3DDataset if d.dataset == "occ3d" else NuScenesOccDataset
    if d.dataset not in ("surroundocc", "synthetic", "occ3d"):
        raise ValueError(f"data.dataset: unknown dataset {d.dataset!r}")
    if d.dataset == "occ3d":
        common["train_mask_camera"] = bool(d.train_mask_camera)
        common["split"] = split
        if info.endswith(".json"):  # the Occ3D release index has no LiDAR: loaded only for a branch that needs it
            from hybridocc.model.build import branch_needs_depth

            common["load_lidar"] = branch_needs_depth(cfg)
    common["resize_mode"] = d.image_resize
    if d.dataset == "synthetic" and not train and os.path.isdir(os.path.join(base, "occ3d")):
        common["camera_mask_root"] = os.path.join(base, "occ3d")  # visible / occluded metrics in eval
    return cls(info, base, cameras=tuple(d.cameras), occ_root=under_root(base, d.occ_root), lidar_dims=lidar_dims,
               fix_v1_lidar2cam=bool(getattr(d, "fix_v1_lidar2cam", False)),
               grid_range=(tuple(d.grid.lo), tuple(d.grid.hi)), **common)
