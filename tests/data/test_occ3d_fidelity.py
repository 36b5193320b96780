"""Occ3D as FB-Occ does it, on the real fixtures: aspect-preserving resize + crop to
256x704 with the matrices following, mask_camera in the training target (no loss outside it), and the
Occ3D release's own annotations.json index."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from hybridocc.config import load_config
from hybridocc.data.datasets import Occ3DDataset, build_dataset
from hybridocc.data.formats import (
    FormatError,
    load_infos,
    occ3d_to_model,
    read_occ3d_annotations,
    read_occ3d_npz,
    rotation_to_quaternion,
    write_legacy_infos,
)
from hybridocc.geometry import OCC3D_GRID
from hybridocc.losses.semantic import ce_loss, geo_scal_loss, sem_scal_loss
from hybridocc.metrics.rayiou import NUSCENES_LIDAR_IN_EGO, scene_ray_origins

from tests.helpers.fixtures import KEYFRAME_DIR, KEYFRAME_PKL

OCC3D_NPZ = "occ3d_cvpr2023/data/29796060110c4163b07f06eff4af0753/labels.npz"
CAMS = ("CAM_FRONT", "CAM_BACK_LEFT")


@pytest.fixture(scope="module")
def occ3d_info(fixtures_dir: Path, tmp_path_factory) -> Path:
    """The real key-frame's cameras/LiDAR with occ_path -> the real labels.npz (another frame's GT: the
    format and the masks are what matter here), as a legacy infos pkl."""
    (rec,) = load_infos(fixtures_dir / KEYFRAME_PKL, fixtures_dir / KEYFRAME_DIR)
    rec.occ_path = str(fixtures_dir / OCC3D_NPZ)
    path = tmp_path_factory.mktemp("occ3d_fid") / "occ3d_infos_train.pkl"
    write_legacy_infos(path, [rec])
    return path


def test_crop_keeps_aspect_and_matrices_follow(occ3d_info: Path) -> None:
    crop = Occ3DDataset(occ3d_info, cameras=CAMS, image_hw=(256, 704), resize_mode="width_crop", load_lidar=False,
                        load_gt=False)[0]
    native = Occ3DDataset(occ3d_info, cameras=CAMS, image_hw=None, pad_divisor=1, load_lidar=False, load_gt=False)[0]
    assert crop.images.shape == (2, 3, 256, 704) and native.images.shape == (2, 3, 900, 1600)
    k0, k1 = native.cam2img.double(), crop.cam2img.double()
    sx, sy = k1[:, 0, 0] / k0[:, 0, 0], k1[:, 1, 1] / k0[:, 1, 1]
    torch.testing.assert_close(sx, torch.full_like(sx, 0.44))
    torch.testing.assert_close(sy, sx)  # aspect kept (the stretch gave 0.44 x 0.284)
    torch.testing.assert_close(k1[:, 1, 2], 0.44 * k0[:, 1, 2] - 140, atol=1e-3, rtol=0)  # bottom 256 of 396 rows
    torch.testing.assert_close(k1[:, 0, 2], 0.44 * k0[:, 0, 2], atol=1e-3, rtol=0)
    # a grid point lands on the same content: compare projections through the two matrices
    p = torch.tensor([6.0, 1.0, 0.5, 1.0], dtype=torch.float64)  # ego frame, ahead of CAM_FRONT
    q0, q1 = native.grid2img[0].double() @ p, crop.grid2img[0].double() @ p
    u0, v0 = q0[0] / q0[2], q0[1] / q0[2]
    u1, v1 = q1[0] / q1[2], q1[1] / q1[2]
    assert float(u1) == pytest.approx(0.44 * float(u0), abs=1e-2)
    assert float(v1) == pytest.approx(0.44 * float(v0) - 140, abs=1e-2)
    # the preset wires it
    cfg = load_config("occ3d", overrides=[f"data.train_info={occ3d_info}", f"data.cameras=[{', '.join(CAMS)}]"])
    ds = build_dataset(cfg, "train", str(occ3d_info.parent))
    assert ds.resize_mode == "width_crop" and ds.train_mask_camera and ds.pad_divisor == 64  # 256x704 needs none
    assert load_config("nuscenes").data.image_resize == "stretch"


def test_training_target_ignores_voxels_outside_mask_camera(occ3d_info: Path, fixtures_dir: Path) -> None:
    raw = read_occ3d_npz(fixtures_dir / OCC3D_NPZ)
    labels = torch.from_numpy(occ3d_to_model(raw.semantics).astype(np.int64))
    visible = torch.from_numpy(raw.mask_camera)
    kw = dict(cameras=CAMS, image_hw=(256, 704), resize_mode="width_crop", load_lidar=False)
    train = Occ3DDataset(occ3d_info, train=True, **kw)[0]
    assert int(visible.sum()) == 43_355
    assert bool((train.voxels[~visible] == 255).all())
    assert torch.equal(train.voxels[visible], labels[visible])
    assert torch.equal(train.mask_camera, visible)
    val = Occ3DDataset(occ3d_info, train=False, **kw)[0]  # evaluation targets: every label (the metric masks)
    assert torch.equal(val.voxels, labels)
    off = Occ3DDataset(occ3d_info, train=True, train_mask_camera=False, **kw)[0]
    assert torch.equal(off.voxels, labels)

    # masked voxels carry no loss: changing the logits there changes nothing, changing a visible one does
    g = torch.Generator().manual_seed(0)
    target = train.voxels.reshape(-1)
    logits = torch.randn(target.numel(), 18, generator=g)
    bumped = logits.clone()
    hidden = (~visible).reshape(-1)
    bumped[hidden] += torch.randn(int(hidden.sum()), 18, generator=g) * 5
    for loss in (ce_loss, geo_scal_loss, sem_scal_loss):
        assert float(loss(bumped, target)) == pytest.approx(float(loss(logits, target)), rel=1e-6), loss.__name__
    seen = int(torch.nonzero(visible.reshape(-1))[0])
    poked = logits.clone()
    poked[seen, target[seen]] += 5  # raise the true class's logit of one visible voxel
    assert float(ce_loss(poked, target)) != pytest.approx(float(ce_loss(logits, target)), rel=1e-6)


# -------------------------------------------------------------------- the release's annotations.json
def _cam2ego(cam: dict) -> np.ndarray:
    return np.asarray(cam["cam2ego"], dtype=np.float64)


def _pose(m: np.ndarray) -> dict:
    return {"translation": m[:3, 3].tolist(), "rotation": rotation_to_quaternion(m[:3, :3]).tolist()}


def _write_annotations(root: Path, fixtures_dir: Path) -> tuple[Path, str, dict]:
    """A small annotations.json in the Occ3D release layout, built from the real key-frame: one train
    scene with two frames (listed next-first, so the prev/next chain decides the order), one val scene."""
    with open(fixtures_dir / KEYFRAME_PKL, "rb") as fh:
        entry = pickle.load(fh)["data_list"][0]
    token = entry["token"]
    key2global = np.asarray(entry["ego2global"], dtype=np.float64)
    lidar2ego = np.asarray(entry["lidar_points"]["lidar2ego"], dtype=np.float64)
    cams = {}
    for name in CAMS:
        c = entry["images"][name]
        m = _cam2ego(c)
        # the camera's own ego pose, recovered from the pkl's lidar2cam (which includes the ego motion
        # between the LiDAR and this camera's exposure): lidar2cam = inv(cam2ego) inv(E_cam) E_key lidar2ego
        e_cam = key2global @ lidar2ego @ np.linalg.inv(np.asarray(c["lidar2cam"], dtype=np.float64)) @ np.linalg.inv(m)
        cams[name] = {
            "img_path": str(fixtures_dir / KEYFRAME_DIR / c["img_path"]),
            "intrinsic": c["cam2img"],
            "extrinsic": {"translation": m[:3, 3].tolist(), "rotation": rotation_to_quaternion(m[:3, :3]).tolist()},
            "ego_pose": _pose(e_cam),
        }
    key_pose = _pose(key2global)
    second = "f" * 32
    frames = {
        second: {"timestamp": 1532402928147951, "camera_sensor": cams, "ego_pose": key_pose, "prev": token, "next": "",
                 "gt_path": f"gts/scene-0061/{second}/labels.npz"},
        token: {"timestamp": 1532402927647951, "camera_sensor": cams, "ego_pose": key_pose, "prev": "", "next": second,
                "gt_path": f"gts/scene-0061/{token}/labels.npz"},
    }
    for t in (token, second):
        folder = root / "gts" / "scene-0061" / t
        folder.mkdir(parents=True)
        os.symlink(fixtures_dir / OCC3D_NPZ, folder / "labels.npz")
    ann = {"train_split": ["scene-0061"], "val_split": ["scene-0103"],
           "scene_infos": {"scene-0061": frames, "scene-0103": {}}}
    path = root / "annotations.json"
    path.write_text(json.dumps(ann))
    return path, token, entry


def test_annotations_json_index_reads_like_the_infos_pkl(tmp_path: Path, fixtures_dir: Path, occ3d_info: Path) -> None:
    path, token, entry = _write_annotations(tmp_path, fixtures_dir)
    recs = read_occ3d_annotations(path, "train")
    assert [r.token for r in recs] == [token, "f" * 32]  # prev -> next order, not the file's
    assert recs[0].occ_path == str(tmp_path / "gts" / "scene-0061" / token / "labels.npz")
    assert recs[0].lidar_path == "" and np.array_equal(recs[0].lidar2ego, np.eye(4))
    assert recs[0].scene == "scene-0061" and recs[0].ego2global is not None  # RayIoU's scene origins
    origins, how = scene_ray_origins(recs, OCC3D_GRID, "ego")
    assert how == "scene ego poses" and origins[token].shape == (2, 3)  # both frames (same pose here)
    assert np.allclose(origins[token].numpy(), [NUSCENES_LIDAR_IN_EGO] * 2)  # no LiDAR calibration in the json
    assert read_occ3d_annotations(path, "val") == []
    with pytest.raises(FormatError, match="test_split"):
        read_occ3d_annotations(path, "test")

    ds = Occ3DDataset(path, split="train", cameras=CAMS, image_hw=(256, 704), resize_mode="width_crop",
                      load_lidar=False, train=True)
    assert len(ds) == 2
    s = ds[0]
    ref = Occ3DDataset(occ3d_info, cameras=CAMS, image_hw=(256, 704), resize_mode="width_crop", load_lidar=False,
                       train=True)[0]
    # ego -> camera from the json's camera->ego extrinsics equals lidar2cam @ ego2lidar from the pkl
    torch.testing.assert_close(s.grid2cam, ref.grid2cam, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(s.grid2img, ref.grid2img, atol=2e-2, rtol=1e-4)
    assert torch.equal(s.images, ref.images) and torch.equal(s.voxels, ref.voxels)
    assert bool((s.voxels[~s.mask_camera] == 255).all())
    with pytest.raises(ValueError, match="no LiDAR"):
        Occ3DDataset(path, split="train", cameras=CAMS)
    # through the config: data.train_info = annotations.json, the NeRF branch off (no depth to supervise)
    cfg = load_config("occ3d", overrides=[f"data.train_info={path}", f"data.cameras=[{', '.join(CAMS)}]",
                                          "model.nerf.enabled=false"])
    built = build_dataset(cfg, "train", str(tmp_path))
    assert len(built) == 2 and not built.load_lidar


def test_annotations_json_loads_lidar_only_for_a_branch_that_needs_depth(tmp_path: Path, fixtures_dir: Path,
                                                                         monkeypatch) -> None:
    """The json index has no LiDAR: it builds for no implicit branch or one whose ``needs_depth`` is false (a
    branch added to the name table at run time), and is refused for the NeRF branch."""
    from hybridocc.model import build

    class NoDepth:
        needs_depth = False

    monkeypatch.setitem(build.IMPLICIT_BRANCHES, "nodepth", NoDepth)
    path, _, _ = _write_annotations(tmp_path, fixtures_dir)
    base = [f"data.train_info={path}", f"data.cameras=[{', '.join(CAMS)}]"]
    for extra in ("model.implicit.kind=none", "model.implicit.kind=nodepth"):
        assert not build_dataset(load_config("occ3d", overrides=[*base, extra]), "train", str(tmp_path)).load_lidar
    with pytest.raises(ValueError, match="no LiDAR"):
        build_dataset(load_config("occ3d", overrides=base), "train", str(tmp_path))
