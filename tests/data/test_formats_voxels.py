"""Voxel label formats: SurroundOcc .npy rows, Occ3D labels.npz, SemanticKITTI packed voxels / labels /
calib / poses — real fixtures where they exist, hand-made files with known answers otherwise."""

from __future__ import annotations

import numpy as np
import pytest

from hybridocc.data.formats import (
    LEARNING_MAP,
    OCC3D_NUM_MODEL_CLASSES,
    FormatError,
    MissingCalibrationError,
    cam2_intrinsics,
    dense_to_rows,
    model_to_occ3d,
    occ3d_to_model,
    read_calib,
    read_label_volume,
    read_occ3d_npz,
    read_packed_bits,
    read_poses,
    read_surroundocc_npy,
    rows_to_dense,
    velo2cam2_matrix,
    write_occ3d_npz,
    write_packed_bits,
    write_surroundocc_npy,
)

OCC3D = "occ3d_cvpr2023/data/29796060110c4163b07f06eff4af0753/labels.npz"
KITTI = "mini_kitti_dataset/dataset/sequences/08"
VOXFORMER_CALIB = "VoxFormer/preprocess/data_odometry_calib/sequences/08/calib.txt"


# ---------------------------------------------------------------------------------- SurroundOcc
def _slow_dense(rows, shape=(200, 200, 16)):
    dense = np.zeros(shape, dtype=np.uint8)
    for x, y, z, label in rows:
        dense[x, y, z] = 255 if label == 0 else label
    return dense


def test_surroundocc_read_matches_reference(tmp_path) -> None:
    rng = np.random.default_rng(0)
    flat = rng.choice(200 * 200 * 16, size=500, replace=False)
    idx = np.stack(np.unravel_index(flat, (200, 200, 16)), axis=1)
    rows = np.c_[idx, rng.integers(1, 17, size=500)].astype(np.int64)
    rows[:3, 3] = 0  # noise
    np.save(tmp_path / "gt.npy", rows)
    dense = read_surroundocc_npy(tmp_path / "gt.npy")
    assert dense.dtype == np.uint8 and dense.shape == (200, 200, 16)
    np.testing.assert_array_equal(dense, _slow_dense(rows.tolist()))
    assert (dense == 255).sum() == 3 and (dense != 0).sum() == 500
    # float rows holding integers (older converters cast to float) are accepted
    np.save(tmp_path / "gt_f.npy", rows.astype(np.float32))
    np.testing.assert_array_equal(read_surroundocc_npy(tmp_path / "gt_f.npy"), dense)


def test_surroundocc_write_round_trip(tmp_path) -> None:
    vol = np.zeros((200, 200, 16), np.uint8)
    vol[0, 0, 0], vol[199, 199, 15], vol[10, 20, 3] = 16, 255, 4
    write_surroundocc_npy(tmp_path / "o.npy", vol)
    rows = np.load(tmp_path / "o.npy")
    assert rows.dtype == np.int64
    assert rows.tolist() == [[0, 0, 0, 16], [10, 20, 3, 4], [199, 199, 15, 0]]  # 255 -> noise label 0
    np.testing.assert_array_equal(read_surroundocc_npy(tmp_path / "o.npy"), vol)
    np.testing.assert_array_equal(dense_to_rows(vol), rows)
    assert [p.name for p in tmp_path.iterdir()] == ["o.npy"]  # no temp file left
    with pytest.raises(ValueError, match="label 20"):
        dense_to_rows(np.full((2, 2, 2), 20, np.uint8))


@pytest.mark.parametrize(
    "rows, problem",
    [
        (np.zeros((3, 3), np.int64), "expected 4 columns"),
        (np.zeros(8, np.int64), "ndim=1"),
        (np.array([[1, -1, 0, 3]]), "negative voxel index"),
        (np.array([[1, 200, 0, 3]]), "outside the grid"),
        (np.array([[1, 2, 16, 3]]), "outside the grid"),
        (np.array([[1, 2, 3, 17]]), "label 17 in row 0 is outside the class set 0..16"),
        (np.array([[1, 2, 3, -2]]), "label -2"),
        (np.array([[1.5, 2, 3, 4]]), "expected integer values"),
        (np.array([[1, 2, 3, 4]], dtype=bool), "expected integer values"),
    ],
)
def test_surroundocc_bad_rows(tmp_path, rows, problem) -> None:
    p = tmp_path / "bad_gt.npy"
    np.save(p, rows)
    with pytest.raises(FormatError) as err:
        read_surroundocc_npy(p)
    assert str(p) in str(err.value) and problem in str(err.value)


def test_surroundocc_missing_and_garbage(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="missing.npy"):
        read_surroundocc_npy(tmp_path / "missing.npy")
    (tmp_path / "junk.npy").write_bytes(b"not numpy at all")
    with pytest.raises(FormatError, match="junk.npy.*not a readable .npy"):
        read_surroundocc_npy(tmp_path / "junk.npy")
    with pytest.raises(FormatError, match="outside the grid"):
        rows_to_dense(np.array([[4, 0, 0, 1]]), grid_shape=(4, 4, 4))


# -------------------------------------------------------------------------------------- Occ3D
def test_occ3d_real_file(fixtures_dir) -> None:
    lab = read_occ3d_npz(fixtures_dir / OCC3D)
    assert lab.semantics.dtype == np.uint8 and lab.semantics.shape == (200, 200, 16)
    assert lab.mask_camera.dtype == bool and lab.mask_lidar.dtype == bool
    assert set(np.unique(lab.semantics).tolist()) == {0, 1, 3, 4, 6, 11, 13, 14, 15, 16, 17}
    assert (lab.semantics != 17).sum() == 39092 and (lab.semantics == 17).sum() == 600908
    assert lab.mask_camera.sum() == 43355 and lab.mask_lidar.sum() == 56601
    model = occ3d_to_model(lab.semantics)
    assert (model == 0).sum() == 600908 and (model == 17).sum() == (lab.semantics == 0).sum()
    assert model.max() < OCC3D_NUM_MODEL_CLASSES
    np.testing.assert_array_equal(model_to_occ3d(model), lab.semantics)


def test_occ3d_label_mapping_table() -> None:
    src = np.array(list(range(18)) + [255], dtype=np.uint8)
    assert occ3d_to_model(src).tolist() == [17] + list(range(1, 17)) + [0, 255]
    assert model_to_occ3d(src).tolist() == [17] + list(range(1, 17)) + [0, 255]
    with pytest.raises(ValueError, match="label 18"):
        occ3d_to_model(np.array([18]))


def test_occ3d_write_round_trip(fixtures_dir, tmp_path) -> None:
    lab = read_occ3d_npz(fixtures_dir / OCC3D)
    out = tmp_path / "scene" / "tok" / "labels.npz"
    write_occ3d_npz(out, lab.semantics, lab.mask_lidar, lab.mask_camera)
    with np.load(out) as npz:
        assert sorted(npz.files) == ["mask_camera", "mask_lidar", "semantics"]
        assert all(npz[k].dtype == np.uint8 for k in npz.files)
    assert out.stat().st_size < 200_000  # compressed (raw would be 3 x 640,000 B)
    back = read_occ3d_npz(out)
    for k in ("semantics", "mask_lidar", "mask_camera"):
        np.testing.assert_array_equal(getattr(back, k), getattr(lab, k))


def test_occ3d_bad_files(tmp_path) -> None:
    ok = np.zeros((200, 200, 16), np.uint8)
    cases = {
        "missing_key.npz": ({"semantics": ok, "mask_lidar": ok}, "missing key(s) ['mask_camera']"),
        "shape.npz": ({"semantics": ok[:199], "mask_lidar": ok, "mask_camera": ok}, "'semantics' has shape (199, 200, 16)"),
        "dtype.npz": ({"semantics": ok.astype(np.float32), "mask_lidar": ok, "mask_camera": ok}, "dtype float32"),
        "value.npz": ({"semantics": ok + 18, "mask_lidar": ok, "mask_camera": ok}, "expected 0..17"),
        "mask.npz": ({"semantics": ok, "mask_lidar": ok + 2, "mask_camera": ok}, "'mask_lidar' has values in [2, 2], expected 0..1"),
    }
    for name, (arrays, problem) in cases.items():
        p = tmp_path / name
        np.savez_compressed(p, **arrays)
        with pytest.raises(FormatError) as err:
            read_occ3d_npz(p)
        assert str(p) in str(err.value) and problem in str(err.value), name
    with pytest.raises(FileNotFoundError, match="nothere.npz"):
        read_occ3d_npz(tmp_path / "nothere.npz")
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04garbage")
    with pytest.raises(FormatError, match="junk.npz"):
        read_occ3d_npz(tmp_path / "junk.npz")
    with pytest.raises(ValueError, match="mask_camera"):
        write_occ3d_npz(tmp_path / "w.npz", ok, ok, ok[:, :, :8])


# ------------------------------------------------------------------------------ SemanticKITTI
def test_kitti_packed_voxels_real(fixtures_dir) -> None:
    occ = read_packed_bits(fixtures_dir / KITTI / "voxels/000000.bin")
    inv = read_packed_bits(fixtures_dir / KITTI / "voxels/000000.invalid")
    occl = read_packed_bits(fixtures_dir / KITTI / "voxels/000000.occluded")
    assert occ.shape == (256, 256, 32) and occ.dtype == bool
    assert (occ.sum(), inv.sum(), occl.sum()) == (12866, 404690, 1049516)
    assert not (occ & inv).any()


def test_kitti_packed_bit_order_and_round_trip(tmp_path) -> None:
    vol = np.zeros((256, 256, 32), bool)
    vol[0, 0, 0] = True  # voxel 0 -> bit 7 of byte 0
    vol[0, 0, 15] = True  # voxel 15 -> bit 0 of byte 1
    write_packed_bits(tmp_path / "v.bin", vol)
    raw = (tmp_path / "v.bin").read_bytes()
    assert len(raw) == 262144 and raw[0] == 0x80 and raw[1] == 0x01 and not any(raw[2:])
    np.testing.assert_array_equal(read_packed_bits(tmp_path / "v.bin"), vol)
    (tmp_path / "short.bin").write_bytes(raw[:-1])
    with pytest.raises(FormatError, match=r"short.bin: packed voxel file has 262143 B, expected 262144 B"):
        read_packed_bits(tmp_path / "short.bin")


def test_kitti_label_learning_map(tmp_path, fixtures_dir) -> None:
    raw = np.zeros((256, 256, 32), np.uint16)
    cases = {0: 0, 52: 255, 252: 1, 1: 255, 99: 255, 10: 1, 40: 9, 60: 9, 81: 19, 259: 5, 254: 6, 7: 255, 65535: 255}
    for i, r in enumerate(cases):
        raw[i, 0, 0] = r
    raw.tofile(tmp_path / "000000.label")
    lab = read_label_volume(tmp_path / "000000.label")
    assert lab.dtype == np.uint8 and lab.shape == (256, 256, 32)
    assert [int(lab[i, 0, 0]) for i in range(len(cases))] == list(cases.values())
    assert (lab[len(cases):] == 0).all()
    assert len(LEARNING_MAP) == 34 and max(LEARNING_MAP.values()) == 19
    inv = np.zeros_like(raw, dtype=bool)
    inv[2, 0, 0] = inv[200, 5, 5] = True
    lab2 = read_label_volume(tmp_path / "000000.label", invalid=inv)
    assert lab2[2, 0, 0] == 255 and lab2[200, 5, 5] == 255 and lab2[0, 0, 0] == 0
    np.full((256, 256, 32), 10, np.uint16).tofile(tmp_path / "cars.label")
    lab3 = read_label_volume(tmp_path / "cars.label", invalid=fixtures_dir / KITTI / "voxels/000000.invalid")
    assert (lab3 == 255).sum() == 404690 and (lab3 == 1).sum() == 256 * 256 * 32 - 404690
    raw[:128].tofile(tmp_path / "half.label")
    with pytest.raises(FormatError, match="half.label: label volume has 2097152 B, expected 4194304 B"):
        read_label_volume(tmp_path / "half.label")


def test_kitti_calib_real(fixtures_dir) -> None:
    mini = read_calib(fixtures_dir / KITTI / "calib.txt")
    assert sorted(mini) == ["P0", "P1", "P2", "P3"] and mini["P2"].shape == (3, 4)
    with pytest.raises(MissingCalibrationError) as err:
        velo2cam2_matrix(mini)
    assert str(fixtures_dir / KITTI / "calib.txt") in str(err.value) and "'Tr'" in str(err.value)
    calib = read_calib(fixtures_dir / VOXFORMER_CALIB)
    assert sorted(calib) == ["P0", "P1", "P2", "P3", "Tr"]
    k = cam2_intrinsics(calib)
    np.testing.assert_allclose([k[0, 0], k[1, 1], k[0, 2], k[1, 2]], [707.0912, 707.0912, 601.8873, 183.1104])
    tr = calib["Tr"]
    np.testing.assert_allclose(tr[:, :3] @ tr[:, :3].T, np.eye(3), atol=1e-5)
    # velodyne x (forward) is camera z (forward); velodyne z (up) is camera -y
    assert tr[2, 0] > 0.999 and tr[1, 2] < -0.999
    v2c = velo2cam2_matrix(calib)
    expected = np.eye(4)
    expected[:3] = tr
    expected[0, 3] += 46.88783 / 707.0912  # cam0 -> cam2 x baseline, ~6.6 cm
    np.testing.assert_allclose(v2c, expected, atol=1e-9)


def test_kitti_calib_bad(tmp_path) -> None:
    good = " ".join(["1.0"] * 12)
    bad = {
        "short.txt": (f"P0: {good}\nP1: {good}\nP2: 1 2 3\nP3: {good}\n", "'P2' has 3 values, expected 12"),
        "nan.txt": (f"P0: {good}\nP1: {good}\nP2: {good.replace('1.0', 'nan', 1)}\nP3: {good}\n", "'P2' contains non-finite"),
        "missing.txt": (f"P0: {good}\nP1: {good}\nP3: {good}\n", "lacks ['P2']"),
        "text.txt": (f"P0: {good}\nP1: a b\n", "'P1' (line 2) has non-numeric"),
        "tr.txt": (f"P0: {good}\nP1: {good}\nP2: {good}\nP3: {good}\nTr: {' '.join(['0'] * 9)}\n", "'Tr' has 9 values"),
    }
    for name, (text, problem) in bad.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(FormatError) as err:
            read_calib(tmp_path / name)
        assert str(tmp_path / name) in str(err.value) and problem in str(err.value), name
    with pytest.raises(FileNotFoundError, match="calib.txt"):
        read_calib(tmp_path / "calib.txt")
    with pytest.raises(FormatError, match=r"'P2' has shape \(3, 3\)"):
        cam2_intrinsics({"P2": np.eye(3)})


def test_kitti_poses(fixtures_dir, tmp_path) -> None:
    poses = read_poses(fixtures_dir / KITTI / "poses.txt")
    assert poses.shape == (4071, 4, 4) and poses.dtype == np.float64
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)
    np.testing.assert_array_equal(poses[:, 3], np.tile([0, 0, 0, 1.0], (4071, 1)))
    r = poses[-1, :3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-4)
    (tmp_path / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(FormatError, match="poses.txt: expected 12 values per line"):
        read_poses(tmp_path / "poses.txt")
