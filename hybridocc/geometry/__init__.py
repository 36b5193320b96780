"""Geometry: voxel grids and camera frames. Every frame conversion of the project lives here."""

from hybridocc.geometry.camera import (
    DEPTH_EPS,
    CameraViews,
    Rays,
    SphericalMapping,
    direction_angles,
    image_transform_matrix,
    intrinsic_4x4,
    lidar2cam_from_sensor2lidar,
    lidar2img_from_legacy,
    lidar2img_from_v1,
    pixel_rays,
    project_points,
    transform_points,
    unproject_pixels,
)
from hybridocc.geometry.grid import (
    NAMED_GRIDS, NUSCENES_GRID, OCC3D_GRID, SEMANTICKITTI_GRID, SYNTHETIC_GRID, VoxelGrid, grid_by_name,
)

__all__ = [
    "DEPTH_EPS", "CameraViews", "Rays", "SphericalMapping", "direction_angles", "image_transform_matrix", "intrinsic_4x4",
    "lidar2cam_from_sensor2lidar", "lidar2img_from_legacy", "lidar2img_from_v1", "pixel_rays",
    "project_points", "transform_points", "unproject_pixels", "NAMED_GRIDS", "SYNTHETIC_GRID", "grid_by_name", "NUSCENES_GRID", "OCC3D_GRID", "SEMANTICKITTI_GRID", "VoxelGrid",
]
