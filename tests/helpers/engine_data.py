"""A tiny on-disk nuScenes-style dataset (legacy infos layout) and tiny engine configs for the engine tests.

Layout under ``root`` (what ``build_dataset`` reads for data.dataset = synthetic / surroundocc):
    infos_train.pkl, infos_val.pkl         legacy {infos, metadata} pkls (paths relative to the pkl folder)
    samples/CAM_FRONT/<token>.png ...       2 cameras, 64 x 96 RGB
    samples/LIDAR_TOP/<token>.bin           float32 x 5 points on the occupied voxels' surfaces
    occ/<token>.npy                         SurroundOcc rows [x, y, z, label] on the 32 x 32 x 8 grid
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.helpers.tiny import BACK, FRONT, TINY_OVERRIDES

from hybridocc.data.formats import (
    CameraRecord,
    SampleRecord,
    write_legacy_infos,
    write_lidar_bin,
    write_surroundocc_npy,
)

GRID_LO = np.array([-12.8, -12.8, -2.0])
GRID_HI = np.array([12.8, 12.8, 4.4])
GRID_SHAPE = (32, 32, 8)
IMAGE_HW = (64, 96)
CAMERAS = ("CAM_FRONT", "CAM_BACK")
NUM_CLASSES = 17


def scene_voxels(rng: np.random.Generator) -> np.ndarray:
    """(32, 32, 8) uint8: road layer (11) at z = 0, 2-3 random cars (4) / a pole (5), a few ignore voxels."""
    vol = np.zeros(GRID_SHAPE, dtype=np.uint8)
    vol[:, :, 0] = 11
    for _ in range(int(rng.integers(2, 4))):
        x, y = rng.integers(2, 26, size=2)
        vol[x:x + 4, y:y + 3, 1:3] = 4
    px, py = rng.integers(0, 31, size=2)
    vol[px, py, 1:7] = 5
    ign = rng.integers(0, 32, size=(6, 2))
    vol[ign[:, 0], ign[:, 1], 7] = 255
    return vol


def lidar_points(vol: np.ndarray, rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    """Points (n, 5) float32 at random positions inside occupied voxels (grid = LiDAR frame)."""
    occ = np.argwhere((vol > 0) & (vol != 255))
    pick = occ[rng.integers(0, len(occ), size=n)]
    size = (GRID_HI - GRID_LO) / np.array(GRID_SHAPE)
    xyz = GRID_LO + (pick + rng.random((n, 3))) * size
    return np.concatenate([xyz, rng.random((n, 1)) * 255, np.zeros((n, 1))], axis=1).astype(np.float32)


def camera_image(vol: np.ndarray, cam: str, rng: np.random.Generator) -> np.ndarray:
    """(64, 96, 3) uint8: a smooth gradient + noise + a bright blob whose place depends on the scene."""
    h, w = IMAGE_HW
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx * 255 / w, yy * 255 / h, np.full((h, w), 128 if cam == "CAM_FRONT" else 60)], -1)
    cars = np.argwhere(vol == 4)
    cx = int(cars[:, 0].mean() * w / GRID_SHAPE[0]) if len(cars) else w // 2
    base[(np.abs(xx - cx) < 8) & (yy > h // 2)] = (230, 40, 40)
    img = base + rng.normal(0, 12, size=base.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def intrinsics() -> np.ndarray:
    k = np.eye(3)
    k[0, 0] = k[1, 1] = 40.0
    k[0, 2], k[1, 2] = IMAGE_HW[1] / 2, IMAGE_HW[0] / 2
    return k


def write_split(root: Path, split: str, count: int, seed: int) -> list[str]:
    """Write ``count`` samples and ``infos_<split>.pkl``; returns the tokens."""
    rng = np.random.default_rng(seed)
    records, tokens = [], []
    for i in range(count):
        token = f"{split}{i:03d}"
        vol = scene_voxels(rng)
        lidar = root / "samples" / "LIDAR_TOP" / f"{token}.bin"
        occ = root / "occ" / f"{token}.npy"
        write_lidar_bin(lidar, lidar_points(vol, rng))
        write_surroundocc_npy(occ, vol, NUM_CLASSES)
        cams = []
        for name, l2c in zip(CAMERAS, (FRONT, BACK)):
            img_path = root / "samples" / name / f"{token}.png"
            img_path.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(camera_image(vol, name, rng)).save(img_path)
            cams.append(CameraRecord(name, str(img_path), intrinsics(), l2c))
        records.append(SampleRecord(token, str(lidar), str(occ), cams, timestamp=float(i)))
        tokens.append(token)
    write_legacy_infos(root / f"infos_{split}.pkl", records)
    return tokens


def make_dataset(root: Path, num_train: int = 6, num_val: int = 3, seed: int = 0) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    write_split(root, "train", num_train, seed)
    write_split(root, "val", num_val, seed + 1)
    return root


ENGINE_OVERRIDES = [
    *TINY_OVERRIDES,
    "data.num_workers=0", "data.image_hw=null", "train.threads=1", "train.log_every=1",
    "train.batch_size=1", "train.max_steps=4", "train.warmup_steps=2", "train.lr=1e-3",
    "train.deterministic=true", "model.backbone.norm_eval=true", "model.transformer.dropout=0.0",
    "model.nerf.enabled=false", "data.train_info=infos_train.pkl", "data.val_info=infos_val.pkl",
    "model.backbone.name=resnet10t", "eval.max_samples=1", "train.keep_last=1",
]
"""Tiny model (ResNet-10t: 5 M parameters, 60 MB checkpoints, ~0.3 s per step on one core) + tiny data, single
thread, deterministic, NeRF off (tests switch it on where they need it), validation on 1 sample, only the
newest checkpoint kept (the test session's temp folders stay small)."""


def engine_overrides(*extra: str) -> list[str]:
    return [*ENGINE_OVERRIDES, *extra]


def engine_config(*extra: str):
    from hybridocc.config import load_config

    return load_config("synthetic", overrides=engine_overrides(*extra))


def engine_dataset(root: Path) -> Path:
    """6 train + 3 val samples on the 32 x 32 x 8 grid, 64 x 96 images under ``root``: the embedded synthetic
    benchmark (hybridocc.synth) when importable, else :func:`make_dataset` (same layout)."""
    try:
        from hybridocc.geometry import VoxelGrid
        from hybridocc.synth import generate_dataset
    except ImportError:
        return make_dataset(root)
    grid = VoxelGrid(tuple(GRID_LO), tuple(GRID_HI), GRID_SHAPE)
    generate_dataset(root, 6, 3, 0, grid, image_hw=IMAGE_HW, workers=1, progress=False)
    return root


def finished_run_in(run: Path, data: Path, steps: int, *extra: str) -> Path:
    """Train the tiny engine config for ``steps`` steps into ``run`` (must finish)."""
    from hybridocc.engine.trainer import TrainOptions, train

    res = train(engine_config(f"train.max_steps={steps}", *extra), run, str(data), TrainOptions(progress=False))
    assert res.status == "finished" and res.step == steps
    return run


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Engine tests run torch single-threaded in this process as in their children (train.threads=1, which
    train() restores on return): 2 OpenMP threads on a busy 2-core machine spin and crawl. Restored after."""
    import torch

    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)
