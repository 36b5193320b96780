"""Paths of fixture files the tests read, relative to the fixtures folder (the ``fixtures_dir`` fixture)."""

from __future__ import annotations

KEYFRAME_LOG = "n015-2018-07-24-11-22-45+0800"
"""The nuScenes log of mmdetection3d's demo key frame: the stem of its info pkl, the prefix of its sensor files."""
KEYFRAME_DIR = "mmdetection3d/demo/data/nuscenes"
KEYFRAME_PKL = f"{KEYFRAME_DIR}/{KEYFRAME_LOG}.pkl"
KEYFRAME_LIDAR_NAME = f"{KEYFRAME_LOG}__LIDAR_TOP__1532402927647951.pcd.bin"
KEYFRAME_LIDAR = f"{KEYFRAME_DIR}/{KEYFRAME_LIDAR_NAME}"
KEYFRAME_JPG = f"{KEYFRAME_DIR}/{KEYFRAME_LOG}__CAM_FRONT__1532402927612460.jpg"

SAMPLES_LOG = "n015-2018-08-02-17-16-37+0800"
"""The nuScenes log of mmdetection3d's test samples (``mmdetection3d/tests/data/nuscenes/samples``)."""
