"""Data: on-disk formats, image augmentation, LiDAR depth maps, datasets and batch containers."""

from hybridocc.data.augment import (
    PhotometricParams,
    PreparedImage,
    apply_photometric,
    prepare_image,
    sample_photometric,
)
from hybridocc.data.batch import CAMERA_ORDER, OccBatch, Sample, SampleMeta, collate
from hybridocc.data.datasets import (
    KITTI_CROP,
    KITTI_TRAIN_SEQUENCES,
    KITTI_VAL_SEQUENCES,
    NuScenesOccDataset,
    Occ3DDataset,
    SemanticKittiDataset,
    build_dataset,
    sample_rng,
)
from hybridocc.data.lidar_depth import lidar_depth_maps, transform_point_cloud

__all__ = [
    "PhotometricParams", "PreparedImage", "apply_photometric", "prepare_image", "sample_photometric",
    "CAMERA_ORDER", "OccBatch", "Sample", "SampleMeta", "collate",
    "KITTI_CROP", "KITTI_TRAIN_SEQUENCES", "KITTI_VAL_SEQUENCES", "NuScenesOccDataset", "Occ3DDataset",
    "SemanticKittiDataset", "build_dataset", "sample_rng",
    "lidar_depth_maps", "transform_point_cloud",
]
