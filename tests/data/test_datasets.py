"""Datasets -> Sample -> OccBatch: the real nuScenes key-frame (v1 pkl), the legacy pkl, a tiny hand-made
SurroundOcc-style dataset through a 2-worker DataLoader, Occ3D (ego frame, real labels.npz),
SemanticKITTI (real scan + calib, tiny hand-made SSC folder), build_dataset, determinism."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from hybridocc.config import load_config
from hybridocc.data import (
    NuScenesOccDataset,
    OccBatch,
    Occ3DDataset,
    SemanticKittiDataset,
    build_dataset,
    collate,
    transform_point_cloud,
)
from hybridocc.data.formats import (
    CameraRecord,
    SampleRecord,
    load_infos,
    write_legacy_infos,
    write_lidar_bin,
    write_packed_bits,
    write_surroundocc_npy,
)
from hybridocc.engine.distributed import ResumableSampler
from hybridocc.engine.loader import make_loader

from tests.helpers.fixtures import KEYFRAME_DIR, KEYFRAME_LIDAR_NAME, KEYFRAME_PKL

LEGACY_PKL = "mmdetection3d_010cd4ba8/tests/data/nuscenes/nus_info.pkl"
OCC3D_NPZ = "occ3d_cvpr2023/data/29796060110c4163b07f06eff4af0753/labels.npz"
KITTI_ROOT = "mini_kitti_dataset/dataset"
KITTI_CALIB_TR = "VoxFormer/preprocess/data_odometry_calib/sequences/08/calib.txt"
CAMS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
CAFFE = dict(mean=(103.530, 116.280, 123.675), std=(1.0, 1.0, 1.0), to_rgb=False)


def _nearest_pixels(points: np.ndarray, k: np.ndarray, lidar2cam: np.ndarray, hw, max_depth: float, min_depth=0.1):
    """Independent reference: {(row, col): nearest z} of points projected with K and lidar2cam (float64)."""
    cam = points[:, :3].astype(np.float64) @ lidar2cam[:3, :3].T + lidar2cam[:3, 3]
    z = cam[:, 2]
    ok = (z >= min_depth) & (z <= max_depth)
    uvw = cam[ok] @ k.T
    col = np.floor(uvw[:, 0] / uvw[:, 2]).astype(np.int64)
    row = np.floor(uvw[:, 1] / uvw[:, 2]).astype(np.int64)
    inside = (col >= 0) & (col < hw[1]) & (row >= 0) & (row < hw[0])
    out: dict = {}
    for r, c, d in zip(row[inside], col[inside], z[ok][inside]):
        if d < out.get((r, c), np.inf):
            out[(int(r), int(c))] = float(d)
    return out


def _pixels_of(depth: torch.Tensor) -> dict:
    rows, cols = torch.nonzero(depth > 0, as_tuple=True)
    return {(int(r), int(c)): float(depth[r, c]) for r, c in zip(rows, cols)}


@pytest.fixture(scope="module")
def demo_raw(fixtures_dir: Path) -> dict:
    """Raw pkl entry + points, read with plain pickle / numpy (independent of our readers)."""
    with open(fixtures_dir / KEYFRAME_PKL, "rb") as fh:
        entry = pickle.load(fh)["data_list"][0]
    pts = np.fromfile(fixtures_dir / KEYFRAME_DIR / entry["lidar_points"]["lidar_path"], dtype=np.float32).reshape(-1, 5)
    return {"entry": entry, "points": pts}


# ----------------------------------------------------------------------------- real key-frame
def test_real_keyframe_native_size(fixtures_dir: Path, demo_raw) -> None:
    ds = NuScenesOccDataset(fixtures_dir / KEYFRAME_PKL, fixtures_dir / KEYFRAME_DIR, cameras=CAMS, depth_max=60.0,
                            load_gt=False, **CAFFE)
    assert len(ds) == 1
    s = ds[0]
    assert s.images.shape == (6, 3, 928, 1600) and s.images.dtype == torch.float32
    assert s.depth.shape == (6, 928, 1600) and s.voxels is None and s.mask_camera is None
    assert s.meta.token == "ca9a282c9e77460f8360f564131a8af5" and s.meta.original_hw == (900, 1600)
    assert s.meta.camera_names == list(CAMS)
    assert torch.all(s.images[:, :, 900:] == 0) and torch.all(s.depth[:, 900:] == 0)  # padding
    # image content: caffe BGR minus mean, straight from the jpg
    entry = demo_raw["entry"]
    jpg = np.asarray(Image.open(fixtures_dir / KEYFRAME_DIR / entry["images"]["CAM_BACK"]["img_path"]).convert("RGB"))
    want = jpg[::97, ::113, ::-1].astype(np.float32) - np.array(CAFFE["mean"], dtype=np.float32)
    np.testing.assert_allclose(s.images[3, :, :900:97, ::113].permute(1, 2, 0).numpy(), want, atol=1e-4)
    # lidar2img = K @ lidar2cam of the pkl
    for n, cam in enumerate(CAMS):
        k4 = np.eye(4)
        k4[:3, :3] = entry["images"][cam]["cam2img"]
        np.testing.assert_allclose(s.grid2img[n].numpy(), k4 @ np.array(entry["images"][cam]["lidar2cam"]), rtol=1e-6, atol=1e-4)


def test_real_keyframe_resized_depth_matches_manual_projection(fixtures_dir: Path, demo_raw) -> None:
    ds = NuScenesOccDataset(fixtures_dir / KEYFRAME_PKL, fixtures_dir / KEYFRAME_DIR, cameras=CAMS, image_hw=(256, 704),
                            depth_max=60.0, load_gt=False, **CAFFE)
    s = ds[0]
    assert s.images.shape == (6, 3, 256, 704) and s.depth.shape == (6, 256, 704)
    entry = demo_raw["entry"]
    counts = []
    for n, cam in enumerate(CAMS):
        k = np.array(entry["images"][cam]["cam2img"], dtype=np.float64)
        k_scaled = np.diag([704 / 1600, 256 / 900, 1.0]) @ k  # manual: u' = u * W'/W, v' = v * H'/H
        ref = _nearest_pixels(demo_raw["points"], k_scaled, np.array(entry["images"][cam]["lidar2cam"]), (256, 704), 60.0)
        got = _pixels_of(s.depth[n])
        assert set(got) == set(ref), cam
        keys = sorted(ref)
        np.testing.assert_allclose([got[q] for q in keys], [ref[q] for q in keys], rtol=1e-6)
        np.testing.assert_allclose(s.cam2img[n, :3, :3].numpy(), k_scaled, rtol=1e-6)
        counts.append(len(got))
    assert min(counts) > 1000, counts


def test_legacy_pkl_loads_and_names_missing_image(fixtures_dir: Path) -> None:
    ds = NuScenesOccDataset(fixtures_dir / LEGACY_PKL, cameras=CAMS, load_gt=False)
    assert len(ds) == 2 and ds.records[0].token == "fd8420396768425eabec9bdddf7e64b6"
    with pytest.raises(FileNotFoundError, match=r"fd8420396768425eabec9bdddf7e64b6.*CAM_FRONT.*__CAM_FRONT__1533201470412460\.jpg"):
        ds[0]
    with pytest.raises(ValueError, match="lacks camera"):
        NuScenesOccDataset(fixtures_dir / LEGACY_PKL, cameras=("CAM_FRONT", "CAM_NOSE"), load_gt=False)


def test_missing_gt_is_a_clear_error(fixtures_dir: Path, tmp_path: Path) -> None:
    ds = NuScenesOccDataset(fixtures_dir / KEYFRAME_PKL, fixtures_dir / KEYFRAME_DIR, cameras=("CAM_FRONT",), image_hw=(90, 160),
                            load_gt=True)
    with pytest.raises(FileNotFoundError, match="ca9a282c9e77460f8360f564131a8af5.*occ_root"):
        ds[0]
    ds = NuScenesOccDataset(fixtures_dir / KEYFRAME_PKL, fixtures_dir / KEYFRAME_DIR, cameras=("CAM_FRONT",), image_hw=(90, 160),
                            occ_root=tmp_path, load_gt=True)
    expected = tmp_path / f"{KEYFRAME_LIDAR_NAME}.npy"
    assert ds.gt_path(ds.records[0]) == str(expected)
    with pytest.raises(FileNotFoundError, match=r"ca9a282c9e77460f8360f564131a8af5.*LIDAR_TOP__1532402927647951\.pcd\.bin\.npy"):
        ds[0]


# -------------------------------------------------------------------- tiny SurroundOcc-style set
GRID = (8, 8, 4)
K_TINY = np.array([[40.0, 0.0, 40.0], [0.0, 40.0, 24.0], [0.0, 0.0, 1.0]])
# nuScenes LiDAR: x right, y forward, z up. Front camera: x_cam = x, y_cam = -z, z_cam = y; back: mirrored.
L2C_FRONT = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
L2C_BACK = np.array([[-1.0, 0, 0, 0], [0, 0, -1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])


def _tiny_volume(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    vol = np.where(rng.random(GRID) < 0.3, rng.integers(1, 17, GRID), 0).astype(np.uint8)
    vol[0, 0, 0] = 255  # noise voxel
    return vol


def _write_tiny(root: Path, num: int = 2, occ_in_infos: bool = True) -> tuple[Path, list[np.ndarray]]:
    rng = np.random.default_rng(0)
    records, vols = [], []
    for i in range(num):
        cams = []
        for name in ("CAM_FRONT", "CAM_BACK"):
            path = root / "samples" / name / f"s{i}_{name}.jpg"
            path.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(rng.integers(0, 256, (48, 80, 3), dtype=np.uint8)).save(path, quality=95)
            cams.append(CameraRecord(name, str(path), K_TINY, L2C_FRONT if name == "CAM_FRONT" else L2C_BACK))
        pts = np.concatenate([rng.uniform([-8, -20, -1], [8, 20, 2], (400, 3)), rng.uniform(0, 1, (400, 2))], 1)
        lidar = root / "samples" / "LIDAR_TOP" / f"s{i}.pcd.bin"
        write_lidar_bin(lidar, pts)
        vol = _tiny_volume(i)
        occ = root / "occ" / f"s{i}.pcd.bin.npy"
        write_surroundocc_npy(occ, vol)
        vols.append(vol)
        records.append(SampleRecord(f"tok{i}", str(lidar), str(occ) if occ_in_infos else "", cams,
                                    lidar2ego=np.eye(4), timestamp=float(i)))
    info = root / "infos_train.pkl"
    write_legacy_infos(info, records)
    return info, vols


def _tiny_dataset(info: Path, **kw) -> NuScenesOccDataset:
    args = dict(grid_shape=GRID, num_classes=17, cameras=("CAM_FRONT", "CAM_BACK"), image_hw=None, pad_divisor=32,
                mean=(123.675, 116.28, 103.53), std=(58.395, 57.12, 57.375), to_rgb=True, photometric_aug=False,
                depth_max=30.0, train=False)
    args.update(kw)
    return NuScenesOccDataset(info, **args)


def test_tiny_dataset_through_two_worker_loader(tmp_path: Path) -> None:
    info, vols = _write_tiny(tmp_path)
    ds = _tiny_dataset(info)
    loader = make_loader(ds, ResumableSampler(len(ds), shuffle=False), batch_size=2, num_workers=2)
    (batch,) = list(loader)
    assert isinstance(batch, OccBatch) and batch.batch_size == 2 and batch.num_cameras == 2
    assert batch.images.shape == (2, 2, 3, 64, 96) and batch.images.dtype == torch.float32
    assert batch.image_hw == (64, 96)
    assert batch.depth.shape == (2, 2, 64, 96) and batch.depth.dtype == torch.float32
    v = batch.views
    assert v.grid2img.shape == v.cam2img.shape == v.grid2cam.shape == (2, 2, 4, 4)
    assert batch.labels is None  # an (8, 8, 4) grid has no 4-level pyramid
    assert batch.voxels.shape == (2, *GRID) and batch.voxels.dtype == torch.int64
    assert batch.mask_camera is None
    assert [m.token for m in batch.meta] == ["tok0", "tok1"]
    for b in range(2):
        assert torch.equal(batch.voxels[b], torch.from_numpy(vols[b].astype(np.int64)))
    assert int(batch.voxels[0, 0, 0, 0]) == 255
    # depth only in the 48 x 80 content, and it matches the manual projection
    assert torch.all(batch.depth[:, :, 48:] == 0) and torch.all(batch.depth[:, :, :, 80:] == 0)
    pts = np.fromfile(ds.records[1].lidar_path, dtype=np.float32).reshape(-1, 5)
    for n, l2c in enumerate((L2C_FRONT, L2C_BACK)):
        assert _pixels_of(batch.depth[1, n]) == pytest.approx(_nearest_pixels(pts, K_TINY, l2c, (48, 80), 30.0))


def test_occ_root_derives_surroundocc_path(tmp_path: Path) -> None:
    info, vols = _write_tiny(tmp_path, num=1, occ_in_infos=False)
    s = _tiny_dataset(info, occ_root=tmp_path / "occ")[0]
    assert s.meta.occ_path == str(tmp_path / "occ" / "s0.pcd.bin.npy")
    assert torch.equal(s.voxels, torch.from_numpy(vols[0].astype(np.int64)))


def test_augmentation_is_deterministic_per_seed_epoch_index(tmp_path: Path) -> None:
    info, _ = _write_tiny(tmp_path)
    a = _tiny_dataset(info, train=True, photometric_aug=True, seed=5)
    b = _tiny_dataset(info, train=True, photometric_aug=True, seed=5)
    assert torch.equal(a[1].images, b[1].images)
    assert not torch.equal(a[0].images, _tiny_dataset(info, train=False, seed=5)[0].images)
    b.set_epoch(1)
    assert not torch.equal(a[1].images, b[1].images)
    a.set_epoch(1)
    assert torch.equal(a[1].images, b[1].images)
    assert not torch.equal(a[1].images, _seeded(info, 6, 1)[1].images)
    # same through shuffling 2-worker loaders: identical order and content for one seed
    runs = []
    for _ in range(2):
        ds = _tiny_dataset(info, train=True, photometric_aug=True, seed=5)
        sampler = ResumableSampler(len(ds), shuffle=True, seed=11)
        sampler.set_epoch(3)
        ds.set_epoch(3)
        loader = make_loader(ds, sampler, batch_size=1, num_workers=2, seed=11)
        runs.append([(bt.meta[0].token, bt.images.clone()) for bt in loader])
    assert [t for t, _ in runs[0]] == [t for t, _ in runs[1]]
    assert all(torch.equal(x, y) for (_, x), (_, y) in zip(*runs))
    # flips keep depth and image consistent: the flipped depth map is the mirror of the unflipped one
    flip = _tiny_dataset(info, train=True, flip_prob=1.0)[0]
    plain = _tiny_dataset(info, train=True)[0]
    assert torch.equal(flip.images[..., :80], plain.images[..., :80].flip(-1))
    assert torch.equal(flip.depth[..., :80], plain.depth[..., :80].flip(-1))


def _seeded(info: Path, seed: int, epoch: int) -> NuScenesOccDataset:
    ds = _tiny_dataset(info, train=True, photometric_aug=True, seed=seed)
    ds.set_epoch(epoch)
    return ds


# ----------------------------------------------------------------------------------------- Occ3D
@pytest.fixture(scope="module")
def occ3d_info(fixtures_dir: Path, tmp_path_factory) -> Path:
    """The real key-frame's records with occ_path -> the real Occ3D labels.npz (another frame's GT: only
    the format matters here), written as a legacy pkl."""
    (rec,) = load_infos(fixtures_dir / KEYFRAME_PKL, fixtures_dir / KEYFRAME_DIR)
    rec.occ_path = str(fixtures_dir / OCC3D_NPZ)
    path = tmp_path_factory.mktemp("occ3d") / "occ3d_infos_val.pkl"
    write_legacy_infos(path, [rec])
    return path


def test_occ3d_ego_frame_labels_and_depth(occ3d_info: Path, demo_raw) -> None:
    cams = ("CAM_FRONT", "CAM_BACK_LEFT")
    ds = Occ3DDataset(occ3d_info, cameras=cams, image_hw=(256, 704), depth_max=50.0)
    s = ds[0]
    assert s.images.shape == (2, 3, 256, 704)
    assert s.voxels.shape == (200, 200, 16) and s.voxels.dtype == torch.int64
    assert s.mask_camera.dtype == torch.bool and int(s.mask_camera.sum()) == 43_355
    assert int((s.voxels == 0).sum()) == 600_908  # Occ3D free (17) -> model 0
    assert set(np.unique(s.voxels.numpy()).tolist()) == {0, 1, 3, 4, 6, 11, 13, 14, 15, 16, 17}  # others 0 -> 17
    # matrices: grid frame = ego -> lidar2cam_grid = lidar2cam @ inv(lidar2ego)
    lidar = NuScenesOccDataset(occ3d_info, cameras=cams, image_hw=(256, 704), depth_max=50.0, load_gt=False)[0]
    l2e = np.array(demo_raw["entry"]["lidar_points"]["lidar2ego"], dtype=np.float64)
    np.testing.assert_allclose(s.grid2cam.double().numpy(), lidar.grid2cam.double().numpy() @ np.linalg.inv(l2e), atol=1e-5)
    np.testing.assert_allclose(s.grid2img.double().numpy(), lidar.grid2img.double().numpy() @ np.linalg.inv(l2e),
                               rtol=1e-5, atol=1e-2)
    assert torch.equal(s.cam2img, lidar.cam2img)
    # depth is the same either way: LiDAR points + LiDAR matrices (what the dataset did) ...
    assert torch.equal(s.depth, lidar.depth)
    # ... and ego points + the Sample's ego matrices (up to float32 rounding of the stored matrices)
    from hybridocc.data import lidar_depth_maps

    ego = lidar_depth_maps(transform_point_cloud(demo_raw["points"], l2e), s.grid2img.double(), (256, 704), 50.0)
    same = ((ego > 0) == (s.depth > 0)).float().mean()
    assert float(same) > 0.9999
    both = (ego > 0) & (s.depth > 0)
    torch.testing.assert_close(ego[both], s.depth[both], rtol=1e-4, atol=1e-4)


def test_occ3d_needs_lidar2ego_and_gt(occ3d_info: Path, tmp_path: Path) -> None:
    info, _ = _write_tiny(tmp_path, num=1)
    recs = load_infos(info)
    recs[0].lidar2ego = None
    recs[0].occ_path = str(tmp_path / "nope" / "labels.npz")
    bad = tmp_path / "no_l2e.pkl"
    write_legacy_infos(bad, recs)
    with pytest.raises(ValueError, match="lidar2ego"):
        Occ3DDataset(bad, cameras=("CAM_FRONT", "CAM_BACK"), image_hw=None)
    recs[0].lidar2ego = np.eye(4)
    write_legacy_infos(bad, recs)
    ds = Occ3DDataset(bad, cameras=("CAM_FRONT", "CAM_BACK"), image_hw=None)
    with pytest.raises(FileNotFoundError, match=r"tok0.*nope/labels\.npz"):
        ds[0]


# --------------------------------------------------------------------------------- SemanticKITTI
def test_semantickitti_real_scan(fixtures_dir: Path) -> None:
    root = fixtures_dir / KITTI_ROOT
    with pytest.raises(Exception, match=r"calib\.txt.*'Tr'"):
        SemanticKittiDataset(root, ["08"], load_gt=False)  # the mini_kitti calib has no Tr line
    ds = SemanticKittiDataset(root, ["08"], load_gt=False, calib_path=fixtures_dir / KITTI_CALIB_TR)
    assert len(ds) == 1 and ds.items == [("08", "000000")]
    s = ds[0]
    assert s.images.shape == (1, 3, 370, 1220) and s.depth.shape == (1, 370, 1220)
    assert s.voxels is None and s.meta.token == "08/000000" and s.meta.original_hw == (370, 1226)
    vals = s.depth[s.depth > 0]
    # measured: 18,662 pixels with depth, 5.1 .. 51.1 m, median 13.6 m
    assert vals.numel() > 10_000
    assert float(vals.min()) >= 0.1 and float(vals.max()) <= 51.2 and 4.0 < float(vals.median()) < 25.0
    # K = P2[:3, :3]; velo2cam2 shifts Tr by P2[0, 3] / fx along x
    calib = {ln.split(":")[0]: np.array(ln.split(":")[1].split(), dtype=np.float64)
             for ln in (fixtures_dir / KITTI_CALIB_TR).read_text().splitlines() if ":" in ln}
    p2 = calib["P2"].reshape(3, 4)
    np.testing.assert_allclose(s.cam2img[0, :3, :3].numpy(), p2[:, :3], rtol=1e-6)
    tr = np.vstack([calib["Tr"].reshape(3, 4), [0, 0, 0, 1]])
    want = tr.copy()
    want[0, 3] += p2[0, 3] / p2[0, 0]
    np.testing.assert_allclose(s.grid2cam[0].numpy(), want, atol=1e-6)
    with pytest.raises(FileNotFoundError, match=r"08/000000.*voxels/000000\.label"):
        SemanticKittiDataset(root, ["08"], load_gt=True, calib_path=fixtures_dir / KITTI_CALIB_TR)[0]


KGRID = (16, 16, 8)


def _write_tiny_kitti(root: Path, seq: str = "08") -> np.ndarray:
    folder = root / "sequences" / seq
    (folder / "image_2").mkdir(parents=True)
    p2 = [50.0, 0, 32.0, 3.0, 0, 50.0, 20.0, 0, 0, 0, 1.0, 0]
    tr = [0, -1.0, 0, 0, 0, 0, -1.0, 0, 1.0, 0, 0, 0]  # velodyne x forward, y left, z up -> camera
    lines = [f"P{i}: " + " ".join(map(str, p2)) for i in range(4)] + ["Tr: " + " ".join(map(str, tr))]
    (folder / "calib.txt").write_text("\n".join(lines) + "\n")
    rng = np.random.default_rng(0)
    for f in ("000000", "000005"):
        Image.fromarray(rng.integers(0, 256, (40, 64, 3), dtype=np.uint8)).save(folder / "image_2" / f"{f}.png")
        pts = np.concatenate([rng.uniform([1, -5, -1], [30, 5, 2], (300, 3)), rng.uniform(0, 1, (300, 1))], 1)
        write_lidar_bin(folder / "velodyne" / f"{f}.bin", pts)
    raw = np.zeros(KGRID, dtype=np.uint16)
    raw[1, 2, 3] = 10  # car -> 1
    raw[4, 5, 6] = 40  # road -> 9
    raw[7, 8, 1] = 52  # other-structure -> 255 (completion rule)
    raw[9, 9, 2] = 10  # car but invalid -> 255
    raw[3, 3, 3] = 81  # traffic-sign -> 19
    (folder / "voxels").mkdir()
    raw.tofile(folder / "voxels" / "000000.label")
    invalid = np.zeros(KGRID, dtype=bool)
    invalid[9, 9, 2] = invalid[0, 0, 0] = True
    write_packed_bits(folder / "voxels" / "000000.invalid", invalid)
    write_packed_bits(folder / "voxels" / "000005.invalid", invalid)  # frame 000005 has no .label
    expected = np.zeros(KGRID, dtype=np.int64)
    expected[1, 2, 3], expected[4, 5, 6], expected[3, 3, 3] = 1, 9, 19
    expected[7, 8, 1] = expected[9, 9, 2] = expected[0, 0, 0] = 255
    return expected


def test_semantickitti_tiny_gt(tmp_path: Path) -> None:
    expected = _write_tiny_kitti(tmp_path)
    kw = dict(grid_shape=KGRID, crop=(0, 0, 32, 60), pad_divisor=8)
    ds = SemanticKittiDataset(tmp_path, ["08"], **kw)
    assert ds.items == [("08", "000000"), ("08", "000005")]
    s = ds[0]
    assert torch.equal(s.voxels, torch.from_numpy(expected))
    assert s.images.shape == (1, 3, 32, 64) and s.depth.shape == (1, 32, 64)
    assert torch.all(s.depth[..., 60:] == 0) and int((s.depth > 0).sum()) > 20
    with pytest.raises(FileNotFoundError, match=r"08/000005.*000005\.label"):
        ds[1]
    assert SemanticKittiDataset(tmp_path, [8], frames=[5], load_gt=False, **kw)[0].voxels is None
    batch = collate([ds[0], ds[0]])
    assert batch.voxels.shape == (2, *KGRID) and batch.images.shape == (2, 1, 3, 32, 64)


# -------------------------------------------------------------------------------- build_dataset
def test_build_dataset_maps_config(tmp_path: Path, fixtures_dir: Path) -> None:
    info, _ = _write_tiny(tmp_path)
    (tmp_path / "infos_val.pkl").write_bytes(info.read_bytes())
    cfg = load_config("synthetic", overrides=[
        "data.cameras=[CAM_FRONT, CAM_BACK]", "data.grid.shape=[8, 8, 4]", "data.photometric_aug=true", "train.seed=9",
    ])
    train = build_dataset(cfg, "train", str(tmp_path))
    val = build_dataset(cfg, "val", str(tmp_path))
    assert type(train) is NuScenesOccDataset and len(train) == 2
    assert train.photometric_aug and train.train and not val.photometric_aug and not val.train
    assert train.seed == 9 and train.grid_shape == (8, 8, 4) and train.cameras == ("CAM_FRONT", "CAM_BACK")
    assert train.to_rgb and train.mean == (123.675, 116.28, 103.53) and train.depth_max == 40.0
    assert val[0].voxels.shape == (8, 8, 4)

    occ = load_config("occ3d", overrides=[f"data.val_info={tmp_path / 'infos_val.pkl'}", "data.cameras=[CAM_FRONT, CAM_BACK]"])
    ds = build_dataset(occ, "val", str(tmp_path), load_gt=False)
    assert type(ds) is Occ3DDataset and ds.image_hw == (256, 704) and ds.num_classes == 18

    kroot = tmp_path / "kitti"
    _write_tiny_kitti(kroot)
    kitti = load_config("semantickitti", overrides=["data.grid.shape=[16, 16, 8]", "data.image_hw=[32, 60]"])
    kval = build_dataset(kitti, "val", str(kroot))
    assert type(kval) is SemanticKittiDataset and kval.items[0] == ("08", "000000")
    with pytest.raises(FileNotFoundError, match="sequences/00"):
        build_dataset(kitti, "train", str(kroot))
    with pytest.raises(ValueError, match="split"):
        build_dataset(cfg, "test", str(tmp_path))


# ------------------------------------------------------------------------------------- synthetic
def test_synthetic_benchmark_through_loader(tmp_path: Path) -> None:
    """hybridocc synth output is read by the nuScenes loader with no special case."""
    synth = pytest.importorskip("hybridocc.synth")
    synth.generate_dataset(tmp_path, num_train=2, num_val=0, seed=0, progress=False)
    cfg = load_config("synthetic")
    ds = build_dataset(cfg, "train", str(tmp_path))
    assert type(ds) is NuScenesOccDataset and len(ds) == 2
    (batch,) = list(make_loader(ds, ResumableSampler(len(ds), shuffle=False), batch_size=2, num_workers=0))
    assert batch.images.shape == (2, 6, 3, 96, 160) and batch.image_hw == (96, 160)
    assert batch.depth.shape == (2, 6, 96, 160) and batch.voxels.shape == (2, 64, 64, 8)
    assert batch.voxels.dtype == torch.int64 and int(batch.voxels.max()) <= 16
    assert torch.all(batch.depth[:, :, 90:] == 0)  # the padded rows
    counts = (batch.depth > 0).flatten(2).sum(-1)
    assert int(counts.min()) > 300, counts.tolist()  # every camera sees the simulated LiDAR
    vals = batch.depth[batch.depth > 0]
    assert float(vals.min()) >= 0.1 and float(vals.max()) <= cfg.data.depth_max
    assert 0 < float((batch.voxels > 0).float().mean()) < 0.5
