"""End-to-end: a tiny generated dataset is in the real formats, deterministic, and self-consistent
(images show the GT classes, LiDAR points lie on GT voxels, masks follow the rays)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from hybridocc.data.batch import CAMERA_ORDER
from hybridocc.data.formats import (
    load_infos, read_lidar_bin, read_occ3d_npz, read_surroundocc_npy, safe_load_pickle,
)
from hybridocc.geometry import NUSCENES_GRID, project_points
from hybridocc.synth import SMALL_GRID, generate_dataset, grid_by_name, make_scene, nuscenes_rig
from hybridocc.synth.generate import SensorSetup, _worker_init, _worker_task, scene_rng, write_scene
from hybridocc.synth.raycast import PinholeRays
from hybridocc.synth.render import PALETTE, shading_range
from hybridocc.synth.scene import (
    CAR, CLASS_NAMES, DRIVEABLE_SURFACE, MANMADE, SIDEWALK, TERRAIN, USED_CLASSES, VEGETATION, generate_scene,
)
from hybridocc.synth.voxelize import voxelize

SEED = 123
HW = (90, 160)
SHAPE = SMALL_GRID.shape


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "a"
    summary = generate_dataset(out, num_train=2, num_val=1, seed=SEED, progress=False)
    return out, summary


@pytest.fixture(scope="module")
def records(dataset):
    out, _ = dataset
    return load_infos(out / "infos_train.pkl") + load_infos(out / "infos_val.pkl")


def _files(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def test_layout_and_formats(dataset, records):
    out, summary = dataset
    assert summary.num_train == 2 and summary.num_val == 1 and len(records) == 3
    rig = nuscenes_rig()
    for rec in records:
        assert len(rec.token) == 32
        assert rec.camera_names == list(CAMERA_ORDER)
        for cam in rec.cameras:
            p = Path(cam.image_path)
            assert p == out / "samples" / cam.name / f"{rec.token}__{cam.name}.jpg" and p.is_file()
            with Image.open(p) as im:
                assert im.format == "JPEG" and im.mode == "RGB" and im.size == (HW[1], HW[0])
        np.testing.assert_allclose(rec.lidar2img, rig.lidar2img(HW), atol=1e-9)
        np.testing.assert_allclose(rec.lidar2ego, rig.lidar2ego, atol=1e-6)  # stored as a quaternion
        assert Path(rec.lidar_path) == out / "samples" / "LIDAR_TOP" / f"{rec.token}__LIDAR_TOP.pcd.bin"
        pts = read_lidar_bin(rec.lidar_path)
        assert pts.dtype == np.float32 and pts.shape[1] == 5 and 20000 < len(pts) <= 32 * 1084
        assert set(np.unique(pts[:, 4]).tolist()) <= set(range(32)) and pts[:, 3].min() >= 0 and pts[:, 3].max() <= 255
        assert np.linalg.norm(pts[:, :3], axis=1).max() < 70.5
        assert Path(rec.occ_path) == out / "occ" / f"{rec.token}.npy"
        rows = np.load(rec.occ_path)
        assert rows.dtype == np.int64 and rows.ndim == 2 and rows.shape[1] == 4
        assert rows[:, 3].min() >= 1 and rows[:, 3].max() <= 16  # label 0 (noise) never written
        dense = read_surroundocc_npy(rec.occ_path, grid_shape=SHAPE)
        occ3d = read_occ3d_npz(out / "occ3d" / rec.token / "labels.npz", shape=SHAPE)
        np.testing.assert_array_equal(occ3d.semantics, np.where(dense == 0, 17, dense))
        with np.load(out / "occ3d" / rec.token / "labels.npz") as npz:
            assert sorted(npz.files) == ["mask_camera", "mask_lidar", "semantics"]
            assert all(npz[k].dtype == np.uint8 for k in npz.files)
    # the raw pkl: legacy layout, paths relative to the folder
    raw = safe_load_pickle(out / "infos_train.pkl")
    info = raw["infos"][0]
    assert not Path(info["lidar_path"]).is_absolute() and info["occ_path"].startswith("occ/")
    cam = info["cams"]["CAM_FRONT"]
    assert cam["data_path"].startswith("samples/CAM_FRONT/")
    assert cam["cam_intrinsic"].shape == (3, 3) and cam["cam_intrinsic"][0, 0] == pytest.approx(126.64172, abs=1e-4)
    assert cam["sensor2lidar_rotation"].shape == (3, 3) and cam["sensor2lidar_translation"].shape == (3,)
    assert len(info["lidar2ego_translation"]) == 3 and len(info["lidar2ego_rotation"]) == 4
    meta = json.loads((out / "meta.json").read_text())
    assert meta["seed"] == SEED and meta["grid"] == SMALL_GRID.to_dict() and meta["image_hw"] == list(HW)
    assert set(meta["class_frequencies"]) == set(CLASS_NAMES) and "version" in meta
    assert "SAME grid" in (out / "README.txt").read_text()
    assert summary.bytes_on_disk == sum(len(b) for b in _files(out).values())


def test_folder_can_be_moved(dataset, tmp_path):
    out, _ = dataset
    moved = tmp_path / "moved"
    shutil.copytree(out, moved)
    for rec in load_infos(moved / "infos_train.pkl"):
        assert Path(rec.occ_path).is_file() and str(rec.occ_path).startswith(str(moved))
        assert all(Path(c.image_path).is_file() for c in rec.cameras)


def test_same_seed_same_bytes(dataset, tmp_path):
    out, _ = dataset
    again = generate_dataset(tmp_path / "b", num_train=2, num_val=1, seed=SEED, progress=False)
    a, b = _files(out), _files(again.out_dir)
    assert a.keys() == b.keys()
    assert {k for k in a if a[k] != b[k]} == set()
    assert any(k.endswith(".jpg") for k in a) and any(k.endswith(".npz") for k in a)
    other = generate_dataset(tmp_path / "c", num_train=1, num_val=0, seed=SEED + 1, progress=False)
    first = sorted((other.out_dir / "occ").iterdir())[0].read_bytes()
    assert all(first != v for k, v in a.items() if k.startswith("occ/"))


def test_worker_path_matches_in_process(tmp_path):
    """What a pool worker writes equals the in-process result (the pool itself only pickles results)."""
    setup = SensorSetup.create(SMALL_GRID, HW)
    direct = write_scene(setup, tmp_path / "direct", SEED, "val", 3)
    _worker_init(SMALL_GRID.to_dict(), HW, str(tmp_path / "worker"), SEED)
    via = _worker_task(("val", 3))
    assert via.record.token == direct.record.token
    np.testing.assert_array_equal(via.class_counts, direct.class_counts)
    assert _files(tmp_path / "direct") == _files(tmp_path / "worker")


# ----------------------------------------------------------------------------- consistency checks
def _first_occupied(dense: np.ndarray, origin: np.ndarray, dirs: np.ndarray, step: float = 0.1, t_max: float = 37.0):
    """Per ray (R, 3): index (3,) of the first occupied voxel met by sampling every ``step`` m, or -1."""
    lo, size = np.asarray(SMALL_GRID.lo), np.asarray(SMALL_GRID.voxel_size)
    shape = np.asarray(SHAPE)
    ts = np.arange(step, t_max, step)
    found = np.full((len(dirs), 3), -1, dtype=np.int64)
    for chunk in np.array_split(np.arange(len(dirs)), 8):
        pts = origin + ts[None, :, None] * dirs[chunk, None, :]
        idx = np.floor((pts - lo) / size).astype(np.int64)
        inside = ((idx >= 0) & (idx < shape)).all(-1)
        cl = np.clip(idx, 0, shape - 1)
        occ = inside & (dense[cl[..., 0], cl[..., 1], cl[..., 2]] != 0)
        hit = occ.any(1)
        k = occ.argmax(1)
        found[chunk[hit]] = idx[hit, k[hit]]
    return found


def _nearest_class(rgb: np.ndarray) -> np.ndarray:
    """rgb (M, 3) -> class (M,) whose base colour, scaled within its brightness range, is nearest."""
    classes = list(USED_CLASSES)
    dists = []
    for c in classes:
        base = PALETTE[c]
        lo, hi = shading_range(c)
        k = np.clip(rgb @ base / (base @ base), lo, hi)
        dists.append(np.linalg.norm(rgb - k[:, None] * base, axis=1))
    return np.asarray(classes)[np.argmin(np.stack(dists, 1), 1)]


@pytest.fixture(scope="module")
def first_hits(records):
    """For every record and camera: first-hit voxels (V, 3), their GT class (V,), the class read from
    the JPEG pixel the voxel centre projects to (V,)."""
    out = []
    for rec in records:
        dense = read_surroundocc_npy(rec.occ_path, grid_shape=SHAPE)
        for cam in rec.cameras:
            rays = PinholeRays.from_lidar2img(cam.lidar2img, HW)
            dirs = rays.dirs[::3, ::3].reshape(-1, 3)
            vox = _first_occupied(dense, rays.origin, dirs)
            vox = np.unique(vox[vox[:, 0] >= 0], axis=0)
            centres = SMALL_GRID.index_to_point(torch.from_numpy(vox), dtype=torch.float64)
            uv, _, vis = project_points(centres[None], torch.from_numpy(cam.lidar2img)[None, None], HW)
            uv, vis = uv[0, 0].numpy(), vis[0, 0].numpy()
            vox, uv = vox[vis], uv[vis]
            px = np.floor(uv * np.array([HW[1], HW[0]])).astype(np.int64)
            image = np.asarray(Image.open(cam.image_path).convert("RGB"), dtype=np.float64)
            seen = _nearest_class(image[px[:, 1], px[:, 0]])
            out.append((rec, cam.name, vox, dense[vox[:, 0], vox[:, 1], vox[:, 2]], seen))
    return out


def test_rendered_pixels_show_the_gt_class(first_hits):
    gt = np.concatenate([h[3] for h in first_hits])
    seen = np.concatenate([h[4] for h in first_hits])
    for c in np.unique(gt):
        print(f"{CLASS_NAMES[c]:18s} n={int((gt == c).sum()):5d} agree={(seen[gt == c] == c).mean():.3f} "
              f"confused with {np.bincount(seen[(gt == c) & (seen != c)], minlength=17).argmax()}")
    print("overall", (seen == gt).mean(), len(gt))
    assert len(gt) > 2000
    assert (seen == gt).mean() >= 0.8
    for c in (DRIVEABLE_SURFACE, MANMADE, VEGETATION, CAR):
        m = gt == c
        if m.sum() >= 30:
            assert (seen[m] == c).mean() >= 0.65, CLASS_NAMES[c]


def test_camera_mask_covers_first_hits_and_hides_interiors(dataset, records):
    out, _ = dataset
    rec = records[0]
    dense = read_surroundocc_npy(rec.occ_path, grid_shape=SHAPE)
    lab = read_occ3d_npz(out / "occ3d" / rec.token / "labels.npz", shape=SHAPE)
    covered, total = 0, 0
    for cam in rec.cameras:
        rays = PinholeRays.from_lidar2img(cam.lidar2img, HW)
        vox = _first_occupied(dense, rays.origin, rays.dirs[::6, ::6].reshape(-1, 3), step=0.01)
        vox = vox[vox[:, 0] >= 0]
        covered += lab.mask_camera[vox[:, 0], vox[:, 1], vox[:, 2]].sum()
        total += len(vox)
    assert total > 1000 and covered >= 0.99 * total
    for rec in records:
        lab = read_occ3d_npz(out / "occ3d" / rec.token / "labels.npz", shape=SHAPE)
        occupied = lab.semantics != 17
        seen = lab.mask_camera & occupied
        assert 0.05 * occupied.sum() < seen.sum() < 0.8 * occupied.sum()  # building interiors stay unseen
        assert (lab.mask_camera & ~occupied).sum() > 1000  # free space in front of the cameras


def test_lidar_points_lie_on_gt_voxels(records, dataset):
    out, _ = dataset
    lo, size = np.asarray(SMALL_GRID.lo), np.asarray(SMALL_GRID.voxel_size)
    for rec in records:
        dense = read_surroundocc_npy(rec.occ_path, grid_shape=SHAPE)
        occ = np.pad(dense != 0, 1)
        near = np.zeros_like(occ)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    near |= np.roll(occ, (dx, dy, dz), axis=(0, 1, 2))
        pts = read_lidar_bin(rec.lidar_path)
        idx = np.floor((pts[:, :3] - lo) / size).astype(np.int64)
        inside = ((idx >= 0) & (idx < np.asarray(SHAPE))).all(1)
        idx = idx[inside]
        assert inside.sum() > 10000
        on = near[idx[:, 0] + 1, idx[:, 1] + 1, idx[:, 2] + 1]
        assert on.mean() >= 0.95
        exact = dense[idx[:, 0], idx[:, 1], idx[:, 2]] != 0
        assert exact.mean() >= 0.9
        mask_lidar = read_occ3d_npz(out / "occ3d" / rec.token / "labels.npz", shape=SHAPE).mask_lidar
        assert mask_lidar[idx[:, 0], idx[:, 1], idx[:, 2]].mean() >= 0.99


def test_lidar_and_cameras_see_the_same_surfaces():
    """LiDAR points projected into each camera lie at the rendered depth of their pixel (same world)."""
    setup = SensorSetup.create(SMALL_GRID, HW)
    data = make_scene(setup, SEED, "train", 0)
    pts = torch.from_numpy(data.lidar_points[:, :3].astype(np.float64))
    l2i = torch.from_numpy(setup.rig.lidar2img(HW))
    uv, depth, vis = project_points(pts[None], l2i[None], HW)
    rel_err = []
    for c, render in enumerate(data.renders):
        m = vis[0, c].numpy()
        px = np.floor(uv[0, c].numpy()[m] * np.array([HW[1], HW[0]])).astype(np.int64)
        centre = setup.rig.camera_centres()[c]
        dist = np.linalg.norm(data.lidar_points[m, :3] - centre, axis=1)
        rel_err.append(np.abs(render.depth[px[:, 1], px[:, 0]] - dist) / dist)
    rel_err = np.concatenate(rel_err)
    assert len(rel_err) > 10000
    print("median rel err", np.median(rel_err), "within 10%", (rel_err < 0.1).mean())
    assert np.median(rel_err) < 0.02 and (rel_err < 0.1).mean() > 0.85


def test_class_frequencies_are_plausible(dataset):
    _, summary = dataset
    f = summary.class_frequencies
    assert sum(f.values()) == pytest.approx(1.0)
    assert f["empty"] > 0.5
    for name in ("driveable_surface", "terrain", "manmade", "vegetation", "car", "sidewalk"):
        assert f[name] > 0, name


def test_layouts_vary_and_a_voxel_prior_is_weak():
    """Over many scenes the big classes are present, and a per-voxel class prior learnt on 16 scenes
    scores a low mIoU on 8 others (the layout varies enough that pixels must be read)."""
    setup = SensorSetup.create(SMALL_GRID, (9, 16))
    labels = np.stack([voxelize(generate_scene(scene_rng(7, "train", i), setup.extent, setup.rig.ground_z), SMALL_GRID)
                       for i in range(24)])
    counts = np.bincount(labels.reshape(-1), minlength=17)
    occupied = counts[1:].sum()
    assert 0.5 < counts[0] / counts.sum() < 0.9
    share = counts / occupied
    assert share[[DRIVEABLE_SURFACE, SIDEWALK, TERRAIN, MANMADE, VEGETATION]].sum() > 0.6
    assert share[DRIVEABLE_SURFACE] > 0.05 and share[VEGETATION] > 0.03 and share[CAR] > 0.02
    # nuScenes-like mix: the road is the largest occupied class, buildings are facades (not 40 % solid blocks)
    assert share[1:].argmax() + 1 == DRIVEABLE_SURFACE and share[MANMADE] < 0.3
    train, val = labels[:16], labels[16:]
    votes = np.stack([(train == c).sum(0) for c in range(17)], -1)
    prior = np.broadcast_to(votes.argmax(-1), val.shape)
    ious = []
    for c in range(1, 17):
        tp = ((prior == c) & (val == c)).sum()
        union = ((prior == c) | (val == c)).sum()
        if (val == c).any():
            ious.append(tp / union)
    assert np.mean(ious) < 0.2
    # the road is not in the same place every time
    road = (labels == DRIVEABLE_SURFACE).any(-1)
    assert 0.2 < road.mean() and (road.mean(0) < 0.95).mean() > 0.5


def test_nuscenes_grid_scene():
    setup = SensorSetup.create(NUSCENES_GRID, (45, 80))
    data = make_scene(setup, 1, "train", 0)
    assert data.labels.shape == (200, 200, 16) and data.mask_camera.shape == (200, 200, 16)
    # the ground (z = -1.84) lies in layer floor((-1.84 + 5) / 0.5) = 6; nothing below it
    assert (data.labels[:, :, 6] != 0).mean() > 0.95
    assert not data.labels[:, :, :6].any()
    assert data.mask_lidar.any() and data.mask_camera.any()


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="num_train"):
        generate_dataset(tmp_path, num_train=-1, num_val=1, seed=0, progress=False)
    with pytest.raises(ValueError, match="at least one scene"):
        generate_dataset(tmp_path, num_train=0, num_val=0, seed=0, progress=False)
    with pytest.raises(ValueError, match="workers"):
        generate_dataset(tmp_path, num_train=1, num_val=0, seed=0, workers=0, progress=False)
    with pytest.raises(ValueError, match="image_hw"):
        generate_dataset(tmp_path, num_train=1, num_val=0, seed=0, image_hw=(4, 4), progress=False)
    with pytest.raises(ValueError, match="unknown grid"):
        grid_by_name("tiny")
    assert grid_by_name("nuscenes") == NUSCENES_GRID
