"""Tiny untrained checkpoints of every preset and the real nuScenes key frame, for the predict tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.helpers.fixtures import KEYFRAME_DIR, KEYFRAME_PKL
from tests.helpers.tiny import TINY_OVERRIDES

OCC3D_NPZ = "occ3d_cvpr2023/data/29796060110c4163b07f06eff4af0753/labels.npz"
KITTI_SEQ = "mini_kitti_dataset/dataset/sequences/08"
KITTI_CALIB_TR = "VoxFormer/preprocess/data_odometry_calib/sequences/08/calib.txt"

_SMALL = [o for o in TINY_OVERRIDES if not o.startswith("data.cameras")] + [
    "model.backbone.name=resnet10t", "model.backbone.pretrained=", "model.backbone.dcn_stages=[false, false, false, false]",
    "model.nerf.enabled=false", "data.num_workers=0", "train.threads=1",
]
PRESET_OVERRIDES: dict[str, list[str]] = {
    "synthetic": ["data.cameras=[CAM_FRONT, CAM_BACK]", "data.image_hw=[64, 112]"],
    "nuscenes": ["data.image_hw=[96, 160]"],
    "surroundocc": ["data.image_hw=[96, 160]", "model.backbone.fpn_channels=16", "model.surroundocc.embed_dims=[16, 16, 16]",
                    "model.surroundocc.num_layers=[1, 1, 1]", "model.surroundocc.num_points=[2, 2, 2]",
                    "model.surroundocc.decoder_dims=[16, 16, 16, 16]"],
    "occ3d": ["data.image_hw=[64, 176]"],
    "semantickitti": ["data.grid.lo=[0.0, -12.8, -2.0]", "data.grid.hi=[25.6, 12.8, 4.4]", "data.image_hw=[64, 208]"],
}
"""Per preset, on top of a tiny ResNet-10t HybridOcc on a 32 x 32 x 8 grid without the NeRF branch."""


def tiny_preset_config(preset: str, *extra: str):
    from hybridocc.config import load_config

    return load_config(preset, overrides=[*_SMALL, *PRESET_OVERRIDES[preset], *extra])


def tiny_checkpoint(path: Path, preset: str, *extra: str, favour_class: int | None = None, seed: int = 0) -> Path:
    """An untrained tiny model of ``preset`` saved as a hybridocc checkpoint (what ``train`` writes: model,
    config, step). favour_class: raise that class's logit bias in every classifier so it is predicted."""
    import torch

    from hybridocc.config import to_dict
    from hybridocc.engine.checkpoint import save_atomic
    from hybridocc.model.build import build_model

    cfg = tiny_preset_config(preset, *extra)
    torch.manual_seed(seed)
    model = build_model(cfg)
    state = model.state_dict()
    if favour_class is not None:
        c = cfg.data.num_classes
        heads = [k for k, v in state.items() if k.endswith("bias") and v.shape == (c,)]
        assert heads, "no classifier bias of num_classes entries"
        for k in heads:
            state[k] = state[k].clone()
            state[k][favour_class] += 2.0
    save_atomic({"model": state, "config": to_dict(cfg), "step": 0}, path)
    return path


def keyframe_cameras(fixtures_dir: Path):
    """The real key frame's camera records (LiDAR-frame lidar2cam, K, image path), in the pkl's order."""
    from hybridocc.data.formats import load_infos

    (rec,) = load_infos(fixtures_dir / KEYFRAME_PKL, fixtures_dir / KEYFRAME_DIR)
    return rec


def rig_rows(rec, names=None, grid_from_lidar: np.ndarray | None = None) -> list[dict]:
    """Camera JSON rows of a SampleRecord: cam2grid = grid_from_lidar^-1 ... i.e. inv(lidar2cam) moved to the grid."""
    g = np.eye(4) if grid_from_lidar is None else grid_from_lidar
    by_name = {c.name: c for c in rec.cameras}
    rows = []
    for name in names or [c.name for c in rec.cameras]:
        c = by_name[name]
        rows.append({"name": name, "image": c.image_path, "intrinsics": c.cam_intrinsic,
                     "cam2grid": np.linalg.inv(c.lidar2cam @ g)})
    return rows
