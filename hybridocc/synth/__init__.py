"""Embedded synthetic surround-view occupancy benchmark (DESIGN.md §6).

``generate_dataset(out_dir, num_train, num_val, seed, grid, image_hw, workers, progress)`` writes
procedural driving scenes in the real formats (legacy info pkls, JPEG images, LiDAR .pcd.bin,
SurroundOcc .npy, Occ3D-style labels.npz). Modules: rig (the real nuScenes camera rig), scene
(analytic world + procedural layout), raycast (ray-primitive intersection), render (cameras),
lidar (spinning LiDAR), voxelize (GT voxels and visibility masks), generate (files on disk).
"""

from hybridocc.synth.generate import (
    DEFAULT_IMAGE_HW,
    GRIDS,
    SMALL_GRID,
    SYNTH_VERSION,
    DatasetSummary,
    SceneData,
    SensorSetup,
    generate_dataset,
    grid_by_name,
    make_scene,
    scene_token,
)
from hybridocc.synth.rig import CameraRig, nuscenes_rig, rig_from_v1_infos
from hybridocc.synth.scene import CLASS_NAMES, Scene, generate_scene

__all__ = [
    "DEFAULT_IMAGE_HW", "GRIDS", "SMALL_GRID", "SYNTH_VERSION", "DatasetSummary", "SceneData", "SensorSetup",
    "generate_dataset", "grid_by_name", "make_scene", "scene_token", "CameraRig", "nuscenes_rig",
    "rig_from_v1_infos", "CLASS_NAMES", "Scene", "generate_scene",
]
