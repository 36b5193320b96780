"""hybridocc check-data (hybridocc/data/check.py) and the data-side checks it guards.

Covered: K vs image size and the bounded spherical grid, grid mismatch (infos
metadata, GT extent, viz), an Occ3D labels.npz that is really a .npy, rotation / intrinsics sanity,
empty LiDAR counted, LiDAR layout from config / infos, data.fix_v1_lidar2cam.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import hybridocc  # noqa: F401  (compat shim before torchvision/timm)
from hybridocc import cli
from hybridocc.config import load_config
from hybridocc.data.check import check_dataset
from hybridocc.data.datasets import NuScenesOccDataset, build_dataset, count_empty_lidar
from hybridocc.data.formats import (
    FormatError,
    load_infos,
    read_occ3d_npz,
    write_legacy_infos,
    write_surroundocc_npy,
)
from hybridocc.synth import generate_dataset

from tests.helpers.fixtures import KEYFRAME_DIR, KEYFRAME_PKL

OCC3D_NPZ = "occ3d_cvpr2023/data/29796060110c4163b07f06eff4af0753/labels.npz"
KITTI_SEQ = "mini_kitti_dataset/dataset/sequences/08"
KITTI_CALIB_TR = "VoxFormer/preprocess/data_odometry_calib/sequences/08/calib.txt"
V1_TEST_PKL = "mmdetection3d/tests/data/nuscenes/nus_info.pkl"


# ------------------------------------------------------------------------------------ helpers
@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    """A tiny synthetic benchmark (2 train + 1 val scenes, 64x64x8 grid); tests copy it before editing."""
    out = tmp_path_factory.mktemp("synth")
    generate_dataset(out, 2, 1, seed=0, progress=False)
    return out


@pytest.fixture()
def synth_copy(synth_root: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "synth"
    shutil.copytree(synth_root, dst)
    return dst


def _edit_infos(root: Path, split: str, edit) -> Path:
    """Load infos_<split>.pkl (our own file, plain pickle), edit(payload) in place, write it back."""
    path = root / f"infos_{split}.pkl"
    payload = pickle.loads(path.read_bytes())
    edit(payload)
    path.write_bytes(pickle.dumps(payload, protocol=4))
    return path


def _cfg(preset: str = "synthetic", *overrides: str):
    return load_config(preset, None, list(overrides))


def _run_cli(capsys, *args: str) -> tuple[int, str]:
    rc = cli.main(["check-data", *args])
    cap = capsys.readouterr()
    out = cap.out + cap.err
    assert "Traceback" not in out
    return rc, out


def _error_lines(out: str) -> list[str]:
    return [ln for ln in out.splitlines() if ln.startswith("error: ")]


# ----------------------------------------------------------------------------- clean datasets
def test_real_keyframe_is_clean_and_58_percent_projects(fixtures_dir: Path) -> None:
    cfg = _cfg("nuscenes", f"data.val_info={Path(KEYFRAME_PKL).name}")
    rep = check_dataset(cfg, fixtures_dir / KEYFRAME_DIR, "val", load_gt=False)
    assert rep.ok, rep.format()
    assert not rep.warnings, rep.warnings
    assert (rep.checked, rep.images, rep.lidar_sweeps, rep.lidar_dims) == (1, 6, 1, 5)
    assert rep.image_sizes == [[900, 1600]]
    # independent count: every point with camera depth > 0 landing inside some 1600x900 image
    (rec,) = load_infos(fixtures_dir / KEYFRAME_PKL, fixtures_dir / KEYFRAME_DIR)
    pts = np.fromfile(rec.lidar_path, dtype=np.float32).reshape(-1, 5)[:, :3].astype(np.float64)
    hit = np.zeros(len(pts), bool)
    for cam in rec.cameras:
        p = pts @ cam.lidar2cam[:3, :3].T + cam.lidar2cam[:3, 3]
        q = p @ cam.cam_intrinsic.T
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
        hit |= (q[:, 2] > 0) & (u >= 0) & (u < 1600) & (v >= 0) & (v < 900)
    assert rep.lidar_points == len(pts) == 34688
    assert rep.lidar_in_any_camera == int(hit.sum()) == 20206
    assert "58.3 %" in rep.format()


def test_real_occ3d_and_kitti_are_clean(fixtures_dir: Path, tmp_path: Path) -> None:
    (rec,) = load_infos(fixtures_dir / KEYFRAME_PKL, fixtures_dir / KEYFRAME_DIR)
    rec.occ_path = str(fixtures_dir / OCC3D_NPZ)
    occ = tmp_path / "occ3d"
    write_legacy_infos(occ / "occ3d_infos_val.pkl", [rec])
    rep = check_dataset(_cfg("occ3d"), occ, "val")
    assert rep.ok and not rep.warnings, rep.format()
    assert rep.gt_files == 1 and rep.gt_max_index == [199, 196, 15]
    free = rep.class_histogram[0]
    assert free == 600908 and sum(rep.class_histogram) == 200 * 200 * 16  # Occ3D 17 (free) -> model 0

    seq = tmp_path / "kitti" / "sequences" / "08"
    seq.mkdir(parents=True)
    for name in ("image_2", "velodyne", "voxels"):
        os.symlink(fixtures_dir / KITTI_SEQ / name, seq / name)
    os.symlink(fixtures_dir / KITTI_CALIB_TR, seq / "calib.txt")
    rep = check_dataset(_cfg("semantickitti"), tmp_path / "kitti", "val", load_gt=False)
    assert rep.ok and not rep.warnings, rep.format()
    assert rep.lidar_dims == 4 and rep.lidar_points == 123389 and rep.image_sizes == [[370, 1226]]
    assert 0 < rep.lidar_in_any_camera < rep.lidar_points


def test_synthetic_clean_via_cli_with_json(synth_root: Path, tmp_path: Path, capsys) -> None:
    rc, out = _run_cli(capsys, "--preset", "synthetic", "--data", str(synth_root), "--json", str(tmp_path / "r.json"))
    assert rc == 0, out
    assert "0 error(s), 0 warning(s): OK" in out and "gt " in out and "classes" in out
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["ok"] is True and data["checked"] == 2 and data["gt_max_index"] == [63, 63, 7]
    assert sum(data["class_histogram"]) + data["ignore_voxels"] == 2 * 64 * 64 * 8
    rc, out = _run_cli(capsys, "--preset", "synthetic", "--data", str(synth_root), "--split", "val", "--quick")
    assert rc == 0 and "1 of 1 samples" in out


# ---------------------------------------------------------------------------- K vs image, bound
def _set_k(payload, **entries) -> None:
    for cam in payload["infos"][0]["cams"].values():
        k = np.array(cam["cam_intrinsic"], dtype=np.float64)
        for key, value in entries.items():
            k[{"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}[key]] = value
        cam["cam_intrinsic"] = k


def test_k_in_wrong_units_is_refused_naming_image(synth_copy: Path, capsys) -> None:
    _edit_infos(synth_copy, "val", lambda p: _set_k(p, fx=1e5, fy=1e5))
    ds = build_dataset(_cfg(), "val", str(synth_copy))
    with pytest.raises(FormatError, match=r"CAM_FRONT.*\.jpg.*fx = 100000 is 625 x the image size 160x90"):
        ds[0]
    rc, out = _run_cli(capsys, "--preset", "synthetic", "--data", str(synth_copy), "--split", "val")
    assert rc == 1 and len(_error_lines(out)) == 6  # one line per camera
    assert all(".jpg" in ln and "fx = 100000" in ln for ln in _error_lines(out))


def test_placeholder_image_with_image_hw_is_refused(synth_copy: Path, capsys) -> None:
    from PIL import Image

    infos = pickle.loads((synth_copy / "infos_val.pkl").read_bytes())
    img = synth_copy / infos["infos"][0]["cams"]["CAM_BACK"]["data_path"]
    Image.new("RGB", (1, 1)).save(img, format="JPEG")
    ds = build_dataset(_cfg("synthetic", "data.image_hw=[90,160]"), "val", str(synth_copy))
    with pytest.raises(FormatError, match=rf"{img.name}.*CAM_BACK.*principal point .* outside the 1x1"):
        ds[0]
    rc, out = _run_cli(capsys, "--preset", "synthetic", "--data", str(synth_copy), "--split", "val",
                       "--set", "data.image_hw=[90,160]")
    (line,) = _error_lines(out)
    assert rc == 1 and img.name in line and "principal point" in line


def test_spherical_grid_size_is_bounded() -> None:
    from hybridocc.model.nerf.spherical import SphericalFeatures

    def k4(f: float) -> torch.Tensor:
        m = torch.eye(4)
        m[0, 0] = m[1, 1] = f
        m[0, 2], m[1, 2] = 80.0, 48.0
        return m

    feats = torch.zeros(1, 2, 3, 1, 1)  # tiny maps: even an unbounded grid would allocate little here
    ok = SphericalFeatures.build(feats, torch.stack([k4(120.0), k4(130.0)])[None], (96, 160))
    assert ok.maps.shape[:3] == (1, 2, 4)
    with pytest.raises(ValueError, match=r"camera 1 of sample 0 .*fx = 3000.*wrong units"):
        SphericalFeatures.build(feats, torch.stack([k4(120.0), k4(3000.0)])[None], (96, 160))


# ---------------------------------------------------------------------------------- grid mismatch
def test_grid_mismatch_with_synthetic_metadata_is_refused(synth_copy: Path, capsys) -> None:
    cfg = _cfg("synthetic", "data.grid.shape=[128,128,16]")
    with pytest.raises(FormatError, match=r"infos_train.pkl: .*grid is shape \[64, 64, 8\].*data.grid"):
        build_dataset(cfg, "train", str(synth_copy))
    with pytest.raises(FormatError, match="lo"):
        build_dataset(_cfg("synthetic", "data.grid.lo=[-51.2,-51.2,-2.4]"), "train", str(synth_copy))
    rc, out = _run_cli(capsys, "--preset", "synthetic", "--data", str(synth_copy),
                       "--set", "data.grid.shape=[128,128,16]")
    (line,) = _error_lines(out)
    assert rc == 1 and "infos_train.pkl" in line and "[64, 64, 8]" in line


def test_gt_on_a_smaller_grid_without_metadata_warns(synth_copy: Path, capsys) -> None:
    _edit_infos(synth_copy, "val", lambda p: p["metadata"].pop("grid"))
    rc, out = _run_cli(capsys, "--preset", "synthetic", "--data", str(synth_copy), "--split", "val",
                       "--set", "data.grid.shape=[128,128,16]")
    assert rc == 0
    assert any("infos_val.pkl" in ln and "[63, 63, 7]" in ln and "smaller grid" in ln
               for ln in out.splitlines() if ln.startswith("warning: "))


def test_gt_index_beyond_grid_names_file(synth_copy: Path, capsys) -> None:
    infos = pickle.loads((synth_copy / "infos_val.pkl").read_bytes())
    gt = synth_copy / infos["infos"][0]["occ_path"]
    rows = np.load(gt)
    rows[0, :3] = [70, 3, 2]
    np.save(gt, rows)
    rc, out = _run_cli(capsys, "--preset", "synthetic", "--data", str(synth_copy), "--split", "val")
    (line,) = _error_lines(out)
    assert rc == 1 and gt.name in line and "outside the grid (64, 64, 8)" in line


def test_viz_refuses_small_grid_rows_on_default_grid(tmp_path: Path, capsys) -> None:
    vol = np.zeros((64, 64, 8), np.uint8)
    vol[:, :, 0] = 11
    vol[10:20, 30:40, 1:3] = 4
    write_surroundocc_npy(tmp_path / "pred.npy", vol)
    rc = cli.main(["viz", "--pred", str(tmp_path / "pred.npy"), "--out", str(tmp_path / "p.html")])
    err = capsys.readouterr().err
    assert rc == 1 and "pred.npy" in err and "--grid" in err and "[63, 63, 2]" in err
    assert not (tmp_path / "p.html").exists()
    assert cli.main(["viz", "--pred", str(tmp_path / "pred.npy"), "--out", str(tmp_path / "p.html"),
                     "--grid", "small"]) == 0
    data = (tmp_path / "p.html").read_text()
    assert '"shape":[64,64,8]' in data
    # a dense volume carries its shape: inferred, with the metric extent of the known 64x64x8 grid
    np.save(tmp_path / "dense.npy", vol)
    assert cli.main(["viz", "--pred", str(tmp_path / "dense.npy"), "--out", str(tmp_path / "d.html")]) == 0
    assert '"shape":[64,64,8]' in (tmp_path / "d.html").read_text()
    assert '"voxelSize":[0.8' in (tmp_path / "d.html").read_text()


# ------------------------------------------------------------------------------- npz that is npy
def test_occ3d_labels_npz_that_is_a_npy(tmp_path: Path) -> None:
    path = tmp_path / "labels.npz"
    with open(path, "wb") as fh:
        np.save(fh, np.zeros((200, 200, 16), np.uint8))
    with pytest.raises(FormatError, match=r"labels.npz: expected an .npz .*single array of shape \(200, 200, 16\)"):
        read_occ3d_npz(path)


def test_occ3d_npz_shape_checked_before_decompressing(tmp_path: Path) -> None:
    path = tmp_path / "labels.npz"
    big = np.zeros((400, 400, 64), np.uint8)  # compresses to a few kB, 10 MB when loaded
    np.savez_compressed(path, semantics=big, mask_lidar=big, mask_camera=big)
    with pytest.raises(FormatError, match=r"'semantics' has shape \(400, 400, 64\), expected \(200, 200, 16\)"):
        read_occ3d_npz(path)


# ---------------------------------------------------------------------------- calibration sanity
def _legacy_cam(payload) -> dict:
    return payload["infos"][0]["cams"]["CAM_FRONT"]


@pytest.mark.parametrize("name, edit, expected", [
    ("reflection", lambda c: c.update(sensor2lidar_rotation=c["sensor2lidar_rotation"] @ np.diag([1.0, 1.0, -1.0])),
     "reflection"),
    ("scaled", lambda c: c.update(sensor2lidar_rotation=1.01 * c["sensor2lidar_rotation"]), "not orthonormal"),
    ("near-singular", lambda c: c.update(sensor2lidar_rotation=c["sensor2lidar_rotation"] @ np.diag([1.0, 1.0, 1e-5])),
     "R^T R - I"),
    ("negative fx", lambda c: c["cam_intrinsic"].__setitem__((0, 0), -120.0), "fx = -120"),
    ("zero K", lambda c: c.update(cam_intrinsic=np.zeros((3, 3))), "all zeros"),
])
def test_bad_calibration_is_refused_at_load(synth_copy: Path, name: str, edit, expected: str) -> None:
    path = _edit_infos(synth_copy, "val", lambda p: edit(_legacy_cam(p)))
    with pytest.raises(FormatError, match="infos_val.pkl") as info:
        load_infos(path)
    assert expected in str(info.value) and "CAM_FRONT" in str(info.value)


def test_v1_rotations_are_checked(fixtures_dir: Path, tmp_path: Path) -> None:
    payload = pickle.loads((fixtures_dir / KEYFRAME_PKL).read_bytes())
    m = np.array(payload["data_list"][0]["images"]["CAM_BACK"]["lidar2cam"])
    m[:3, :3] *= -1.0  # det -1
    payload["data_list"][0]["images"]["CAM_BACK"]["lidar2cam"] = m.tolist()
    (tmp_path / "v1.pkl").write_bytes(pickle.dumps(payload))
    with pytest.raises(FormatError, match=r"v1.pkl: .*images\[CAM_BACK\].lidar2cam rotation: not a rotation"):
        load_infos(tmp_path / "v1.pkl", fixtures_dir / KEYFRAME_DIR)


def test_empty_lidar_in_training_warns_once_and_is_counted(synth_copy: Path) -> None:
    import hybridocc.data.datasets as datasets

    infos = pickle.loads((synth_copy / "infos_train.pkl").read_bytes())
    for info in infos["infos"]:
        (synth_copy / info["lidar_path"]).write_bytes(b"")
    ds = build_dataset(_cfg(), "train", str(synth_copy))
    datasets._EMPTY_LIDAR_WARNED = False
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        metas = [ds[0].meta, ds[1].meta]
    hits = [w for w in caught if "empty LiDAR sweep" in str(w.message)]
    assert len(hits) == 1 and ".pcd.bin" in str(hits[0].message)
    assert [m.num_lidar_points for m in metas] == [0, 0] and count_empty_lidar(metas) == 2
    val = build_dataset(_cfg(), "val", str(synth_copy))[0].meta
    assert val.num_lidar_points > 0 and count_empty_lidar([val]) == 0


def _v1_with_lidar(fixtures_dir: Path, tmp_path: Path, points: np.ndarray, num_pts_feats) -> Path:
    tmp_path.mkdir(parents=True, exist_ok=True)
    payload = pickle.loads((fixtures_dir / KEYFRAME_PKL).read_bytes())
    lidar = tmp_path / "sweep.bin"
    points.astype("<f4").tofile(lidar)
    entry = payload["data_list"][0]
    entry["lidar_points"]["lidar_path"] = str(lidar)
    if num_pts_feats is None:
        entry["lidar_points"].pop("num_pts_feats", None)
    else:
        entry["lidar_points"]["num_pts_feats"] = num_pts_feats
    for img in entry["images"].values():
        img["img_path"] = str(fixtures_dir / KEYFRAME_DIR / img["img_path"])
    path = tmp_path / "v1.pkl"
    path.write_bytes(pickle.dumps(payload))
    return path


def test_lidar_layout_comes_from_infos_or_config(fixtures_dir: Path, tmp_path: Path) -> None:
    raw = np.fromfile(fixtures_dir / KEYFRAME_DIR / pickle.loads((fixtures_dir / KEYFRAME_PKL).read_bytes())["data_list"][0]
                      ["lidar_points"]["lidar_path"], dtype=np.float32).reshape(-1, 5)
    # 20000 x 16 B = 320000 B, a multiple of 20: a reader guessing the layout from the size parses it as 5 features
    pts4 = raw[:20000, :4]
    kw = dict(cameras=("CAM_FRONT",), image_hw=(90, 160), load_gt=False)
    ref = NuScenesOccDataset(_v1_with_lidar(fixtures_dir, tmp_path / "a", raw[:20000], 5), **kw)[0].depth
    got = NuScenesOccDataset(_v1_with_lidar(fixtures_dir, tmp_path / "b", pts4, 4), **kw)[0].depth
    assert torch.equal(got, ref) and (got > 0).sum() > 100
    # no num_pts_feats in the infos: the config says it
    info = _v1_with_lidar(fixtures_dir, tmp_path / "c", pts4, None)
    assert torch.equal(NuScenesOccDataset(info, lidar_dims=4, **kw)[0].depth, ref)
    with pytest.raises(FormatError, match=r"sweep.bin: LiDAR file size 320000 B is not a multiple of 12 B"):
        NuScenesOccDataset(info, lidar_dims=3, **kw)[0]
    # infos and config disagree: refused naming the pkl
    with pytest.raises(FormatError, match=r"v1.pkl: .*num_pts_feats = 4 .*data.lidar_dims = 5"):
        NuScenesOccDataset(tmp_path / "b" / "v1.pkl", lidar_dims=5, **kw)


def test_lidar_dims_config_key_reaches_the_dataset(synth_copy: Path) -> None:
    assert build_dataset(_cfg(), "val", str(synth_copy)).lidar_dims == 0
    assert build_dataset(_cfg("synthetic", "data.lidar_dims=4"), "val", str(synth_copy)).lidar_dims == 4
    with pytest.raises(FormatError, match=r"\.pcd\.bin: LiDAR file size .* not a multiple of 16 B"):
        build_dataset(_cfg("synthetic", "data.lidar_dims=4"), "val", str(synth_copy))[0]


# ----------------------------------------------------------------------------- fix_v1_lidar2cam
def test_fix_v1_lidar2cam_is_a_config_key(fixtures_dir: Path, tmp_path: Path) -> None:
    root = fixtures_dir / "mmdetection3d/tests/data/nuscenes"
    cfg = _cfg("nuscenes", "data.val_info=nus_info.pkl")
    with pytest.raises(FormatError, match=r"--set data.fix_v1_lidar2cam=true"):
        build_dataset(cfg, "val", str(root), load_gt=False)
    ds = build_dataset(_cfg("nuscenes", "data.val_info=nus_info.pkl", "data.fix_v1_lidar2cam=true"), "val",
                       str(root), load_gt=False)
    fixed = load_infos(fixtures_dir / V1_TEST_PKL, fix_v1_lidar2cam=True)
    np.testing.assert_allclose(ds.records[0].cameras[0].lidar2cam, fixed[0].cameras[0].lidar2cam)


# ------------------------------------------------------------------------------------- tokens
def test_duplicate_and_empty_tokens_are_errors(synth_copy: Path, capsys) -> None:
    def dup(p):
        p["infos"][1]["token"] = p["infos"][0]["token"]

    _edit_infos(synth_copy, "train", dup)
    rc, out = _run_cli(capsys, "--preset", "synthetic", "--data", str(synth_copy))
    (line,) = _error_lines(out)
    assert rc == 1 and "infos_train.pkl: sample #1" in line and "repeats sample #0" in line
    _edit_infos(synth_copy, "train", lambda p: p["infos"][0].update(token=""))
    rc, out = _run_cli(capsys, "--preset", "synthetic", "--data", str(synth_copy))
    assert rc == 1 and any("sample #0: empty token" in ln for ln in _error_lines(out))


def test_check_dataset_reuses_a_built_dataset_and_limits_samples(synth_root: Path) -> None:
    cfg = _cfg()
    ds = build_dataset(cfg, "train", str(synth_root))
    rep = check_dataset(cfg, str(synth_root), "train", max_samples=1, quick=True, dataset=ds)
    assert rep.ok and rep.checked == 1 and rep.num_samples == 2 and rep.lidar_in_camera == {}
    assert isinstance(rep.format(), str) and rep.errors == [] and isinstance(rep.warnings, list)
