"""On-disk formats: readers and (atomic) writers for the real dataset files.

SurroundOcc GT .npy, Occ3D labels.npz, SemanticKITTI packed voxels / labels / calib / poses, LiDAR
.bin, images, nuScenes info pkls (legacy and mmdet3d v1) through a restricted unpickler.
"""

from hybridocc.data.formats._io import FormatError, atomic_write
from hybridocc.data.formats.calib import check_intrinsics, check_rigid, check_rotation
from hybridocc.data.formats.images import read_image_rgb
from hybridocc.data.formats.lidar import read_lidar_bin, write_lidar_bin
from hybridocc.data.formats.nuscenes_infos import (
    CameraRecord,
    SampleRecord,
    ego2lidar_from_lidar2ego,
    load_infos,
    load_infos_with_metadata,
    order_cameras,
    pose_matrix,
    quaternion_to_rotation,
    rotation_to_quaternion,
    write_legacy_infos,
)
from hybridocc.data.formats.occ3d import (
    OCC3D_FREE,
    OCC3D_GRID_SHAPE,
    OCC3D_NUM_CLASSES,
    OCC3D_NUM_MODEL_CLASSES,
    Occ3DLabels,
    model_to_occ3d,
    occ3d_to_model,
    read_occ3d_annotations,
    read_occ3d_npz,
    write_occ3d_npz,
    write_occ3d_semantics,
)
from hybridocc.data.formats.safe_pickle import SafeUnpickler, UnsafePickleError, safe_load_pickle, safe_loads
from hybridocc.data.formats.semantickitti import (
    LEARNING_MAP,
    LEARNING_MAP_INV,
    SEMANTICKITTI_GRID_SHAPE,
    SEMANTICKITTI_NUM_CLASSES,
    KittiCalib,
    MissingCalibrationError,
    cam2_intrinsics,
    map_raw_labels,
    read_calib,
    read_label_volume,
    read_packed_bits,
    read_poses,
    velo2cam2_matrix,
    write_label_volume,
    write_packed_bits,
)
from hybridocc.data.formats.surroundocc import (
    SURROUNDOCC_GRID_SHAPE,
    SURROUNDOCC_NUM_CLASSES,
    dense_to_rows,
    read_surroundocc_npy,
    rows_to_dense,
    write_surroundocc_npy,
)

__all__ = [
    "FormatError", "atomic_write", "check_intrinsics", "check_rigid", "check_rotation",
    "read_image_rgb", "read_lidar_bin", "write_lidar_bin",
    "CameraRecord", "SampleRecord", "ego2lidar_from_lidar2ego", "load_infos", "load_infos_with_metadata",
    "order_cameras", "pose_matrix",
    "quaternion_to_rotation", "rotation_to_quaternion", "write_legacy_infos",
    "OCC3D_FREE", "OCC3D_GRID_SHAPE", "OCC3D_NUM_CLASSES", "OCC3D_NUM_MODEL_CLASSES", "Occ3DLabels",
    "model_to_occ3d", "occ3d_to_model", "read_occ3d_annotations", "read_occ3d_npz", "write_occ3d_npz",
    "write_occ3d_semantics",
    "SafeUnpickler", "UnsafePickleError", "safe_load_pickle", "safe_loads",
    "LEARNING_MAP", "LEARNING_MAP_INV", "SEMANTICKITTI_GRID_SHAPE", "SEMANTICKITTI_NUM_CLASSES", "KittiCalib", "MissingCalibrationError",
    "cam2_intrinsics", "map_raw_labels", "read_calib", "read_label_volume", "read_packed_bits", "read_poses",
    "velo2cam2_matrix", "write_label_volume", "write_packed_bits",
    "SURROUNDOCC_GRID_SHAPE", "SURROUNDOCC_NUM_CLASSES", "dense_to_rows", "read_surroundocc_npy", "rows_to_dense",
    "write_surroundocc_npy",
]
