"""``hybridocc predict`` for every preset, in each dataset's own format, and never over its own inputs.

Formats: SurroundOcc rows ``.npy`` (synthetic, nuscenes, surroundocc), Occ3D ``semantics`` ``.npz`` (17 = free),
SemanticKITTI ``.label`` (uint16 raw ids) under ``sequences/<seq>/predictions/``. Each is checked against the
model run directly on the same sample. Overwrite guard: an ``--out`` whose files would replace the GT, an image
or a LiDAR file the infos reference (directly, through a symlinked folder or file, or a hard link) is refused
with one line naming the file, before anything is written.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import hybridocc  # noqa: F401  (before timm / torchvision)
from hybridocc import cli
from hybridocc.data.batch import collate
from hybridocc.data.formats import (
    cam2_intrinsics,
    ego2lidar_from_lidar2ego,
    load_infos,
    model_to_occ3d,
    read_calib,
    read_label_volume,
    read_surroundocc_npy,
    velo2cam2_matrix,
    write_legacy_infos,
)
from hybridocc.data.formats.camera_rig import write_camera_rig
from hybridocc.engine.inference import _kitti_datasets, infos_dataset, load_model

from tests.helpers.faults import one_line, temp_files
from tests.helpers.fixtures import KEYFRAME_DIR, KEYFRAME_PKL
from tests.helpers.predict import (
    KITTI_CALIB_TR,
    KITTI_SEQ,
    OCC3D_NPZ,
    rig_rows,
    tiny_checkpoint,
)

GRID = (32, 32, 8)
SMALL_GRID = ["data.grid.lo=[-25.6, -25.6, -2.4]", "data.grid.hi=[25.6, 25.6, 4.0]", "data.grid.shape=[64, 64, 8]"]
"""The grid of ``hybridocc synth``'s default benchmark (the synthetic preset's)."""


def _cli(capsys, args: list[str]) -> tuple[int, str, str]:
    rc = cli.main([*args, "--no-progress"])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _reference(ckpt: Path, dataset_of) -> np.ndarray:
    """The model's labels (X, Y, Z) uint8 on the first sample of ``dataset_of(cfg)``."""
    model, cfg, _ = load_model(ckpt)
    with torch.no_grad():
        return model(collate([dataset_of(cfg)[0]])).labels()[0].numpy().astype(np.uint8)


# ----------------------------------------------------------------------------------------------- data
@pytest.fixture(scope="module")
def ds(tmp_path_factory) -> Path:
    """``hybridocc synth --out ds --num-train 3 --num-val 2 --seed 1``."""
    root = tmp_path_factory.mktemp("synth") / "ds"
    assert cli.main(["synth", "--out", str(root), "--num-train", "3", "--num-val", "2", "--seed", "1"]) == 0
    return root


@pytest.fixture(scope="module")
def occ3d_infos(tmp_path_factory, fixtures_dir: Path) -> Path:
    """The real key frame as BEVDet-style Occ3D infos (lidar2ego; occ_gt_path = the real labels.npz)."""
    root = tmp_path_factory.mktemp("occ3d")
    shutil.copy(fixtures_dir / OCC3D_NPZ, root / "labels.npz")
    (rec,) = load_infos(fixtures_dir / KEYFRAME_PKL, fixtures_dir / KEYFRAME_DIR)
    rec.occ_path = str(root / "labels.npz")
    write_legacy_infos(root / "occ3d_infos_val.pkl", [rec])
    return root / "occ3d_infos_val.pkl"


@pytest.fixture(scope="module")
def kitti(tmp_path_factory, fixtures_dir: Path) -> Path:
    """A SemanticKITTI root with sequence 08 frame 000000 (real image_2 and calib with Tr)."""
    root = tmp_path_factory.mktemp("kitti")
    seq = root / "sequences" / "08"
    (seq / "image_2").mkdir(parents=True)
    shutil.copy(fixtures_dir / KITTI_SEQ / "image_2/000000.png", seq / "image_2/000000.png")
    shutil.copy(fixtures_dir / KITTI_CALIB_TR, seq / "calib.txt")
    return root


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("ckpts")
    extra = {"synthetic": SMALL_GRID}
    favour = {"occ3d": 17}  # the model's "others" (Occ3D's 0) is then predicted
    return {p: tiny_checkpoint(folder / f"{p}.pt", p, *extra.get(p, []), favour_class=favour.get(p))
            for p in ("synthetic", "nuscenes", "surroundocc", "occ3d", "semantickitti")}


# -------------------------------------------------------------------------------------- every preset
@pytest.mark.parametrize("preset", ["nuscenes", "surroundocc"])
def test_predict_nuscenes_presets_write_surroundocc_rows(preset, ckpts, fixtures_dir, tmp_path, capsys):
    pkl = fixtures_dir / KEYFRAME_PKL
    rc, stdout, err = _cli(capsys, ["predict", "--checkpoint", str(ckpts[preset]), "--info", str(pkl),
                                    "--out", str(tmp_path / "pred")])
    assert rc == 0 and "wrote 1 predictions" in stdout, err
    (rec,) = load_infos(pkl, fixtures_dir / KEYFRAME_DIR)
    got = read_surroundocc_npy(tmp_path / "pred" / f"{rec.token}.npy", GRID, 17)
    assert np.array_equal(got, _reference(ckpts[preset], lambda cfg: infos_dataset(cfg, pkl)))
    assert (tmp_path / "pred" / f"{rec.token}.png").is_file()


def test_predict_synthetic_writes_surroundocc_rows(ckpts, ds, tmp_path, capsys):
    info = ds / "infos_val.pkl"
    rc, stdout, err = _cli(capsys, ["predict", "--checkpoint", str(ckpts["synthetic"]), "--info", str(info),
                                    "--out", str(tmp_path / "pred"), "--no-png"])
    assert rc == 0 and "wrote 2 predictions" in stdout, err
    tokens = [r.token for r in load_infos(info)]
    assert sorted(p.name for p in (tmp_path / "pred").iterdir()) == sorted(f"{t}.npy" for t in tokens)
    got = read_surroundocc_npy(tmp_path / "pred" / f"{tokens[0]}.npy", (64, 64, 8), 17)
    assert np.array_equal(got, _reference(ckpts["synthetic"], lambda cfg: infos_dataset(cfg, info)))


def test_predict_occ3d_writes_occ3d_semantics(ckpts, occ3d_infos, tmp_path, capsys):
    ckpt = ckpts["occ3d"]
    rc, stdout, err = _cli(capsys, ["predict", "--checkpoint", str(ckpt), "--info", str(occ3d_infos),
                                    "--out", str(tmp_path / "pred"), "--json", str(tmp_path / "p.json")])
    assert rc == 0 and "wrote 1 predictions" in stdout, err
    (rec,) = load_infos(occ3d_infos)
    assert sorted(p.name for p in (tmp_path / "pred").iterdir()) == [f"{rec.token}.npz", f"{rec.token}.png"]
    expected = _reference(ckpt, lambda cfg: infos_dataset(cfg, occ3d_infos))
    assert (expected == 17).any()  # the model's "others", which no SurroundOcc file can hold
    with np.load(tmp_path / "pred" / f"{rec.token}.npz") as npz:
        assert npz.files == ["semantics"]
        sem = npz["semantics"]
    assert sem.dtype == np.uint8 and sem.shape == GRID
    assert np.array_equal(sem, model_to_occ3d(expected))
    assert (sem == 0).sum() == (expected == 17).sum() and (sem == 17).sum() == (expected == 0).sum()  # 17 = free

    # the same frame from a camera JSON (grid frame = ego: cam2grid = cam -> ego) gives the same file
    ego2lidar = ego2lidar_from_lidar2ego(rec.lidar2ego)
    (src,) = load_infos(occ3d_infos)
    cams = write_camera_rig(tmp_path / "rig.json", rig_rows(src, grid_from_lidar=ego2lidar), token=rec.token)
    rc, stdout, err = _cli(capsys, ["predict", "--checkpoint", str(ckpt), "--cameras", str(cams),
                                    "--out", str(tmp_path / "cams"), "--no-png", "--no-html"])
    assert rc == 0, err
    with np.load(tmp_path / "cams" / f"{rec.token}.npz") as npz:
        assert np.array_equal(npz["semantics"], sem)


def test_predict_semantickitti_writes_label_files(ckpts, kitti, tmp_path, capsys):
    ckpt = ckpts["semantickitti"]
    seq = kitti / "sequences" / "08"
    expected = _reference(ckpt, lambda cfg: _kitti_datasets(seq, cfg)[0])
    for info, out in ((seq, tmp_path / "from_seq"), (kitti, tmp_path / "from_root")):
        rc, stdout, err = _cli(capsys, ["predict", "--checkpoint", str(ckpt), "--info", str(info), "--out", str(out)])
        assert rc == 0 and "wrote 1 predictions" in stdout, err
        label = out / "sequences" / "08" / "predictions" / "000000.label"
        assert label.stat().st_size == 2 * int(np.prod(GRID))  # uint16 per voxel
        raw = np.fromfile(label, dtype="<u2")
        assert set(np.unique(raw).tolist()) <= {0, 10, 11, 15, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 70, 71, 72,
                                                80, 81}
        assert np.array_equal(read_label_volume(label, None, GRID), expected)
        assert label.with_suffix(".png").is_file()

    # one camera JSON from the calibration (K = P2, cam2grid = inv(velo -> cam2)): the same prediction
    calib = read_calib(seq / "calib.txt")
    rows = [{"name": "CAM2", "image": str(seq / "image_2/000000.png"), "intrinsics": cam2_intrinsics(calib),
             "cam2grid": np.linalg.inv(velo2cam2_matrix(calib))}]
    cams = write_camera_rig(tmp_path / "kitti_cam.json", rows)
    rc, stdout, err = _cli(capsys, ["predict", "--checkpoint", str(ckpt), "--cameras", str(cams),
                                    "--out", str(tmp_path / "cams"), "--no-html"])
    assert rc == 0 and "(1 camera: CAM2)" in stdout, err
    assert np.array_equal(read_label_volume(tmp_path / "cams" / "kitti_cam.label", None, GRID), expected)


def test_predict_semantickitti_refuses_a_file_or_an_empty_folder(ckpts, kitti, tmp_path, capsys):
    for info, expected in ((kitti / "sequences" / "08" / "calib.txt", "not a file"),
                           (tmp_path, "no SemanticKITTI sequence folder")):
        rc, _, err = _cli(capsys, ["predict", "--checkpoint", str(ckpts["semantickitti"]), "--info", str(info),
                                   "--out", str(tmp_path / "out")])
        line = one_line(err)
        assert rc == 1 and f"--info {info}" in line and expected in line, line
        assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------ overwrite guard
def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture()
def ds_copy(ds, tmp_path) -> Path:
    dst = tmp_path / "dgt"
    shutil.copytree(ds, dst)
    return dst


def _refused(capsys, ckpt: Path, info: Path, out: Path, gt_dir: Path, token: str, via: str) -> None:
    before = _digest(gt_dir)
    rc, stdout, err = _cli(capsys, ["predict", "--checkpoint", str(ckpt), "--info", str(info), "--out", str(out)])
    line = one_line(err)
    assert rc == 1 and "wrote" not in stdout, (via, err)
    assert line.startswith(f"hybridocc predict: error: --out {out}: writing {out / (token + '.npy')} would replace "
                           f"the ground truth of sample {token} ({gt_dir / (token + '.npy')}), an input of {info}"), line
    assert _digest(gt_dir) == before and not temp_files(gt_dir), via


def test_predict_refuses_an_out_over_the_ground_truth(ckpts, ds_copy, tmp_path, capsys, monkeypatch):
    ckpt, info, gt_dir = ckpts["synthetic"], ds_copy / "infos_val.pkl", ds_copy / "occ"
    token = load_infos(info)[0].token
    _refused(capsys, ckpt, info, gt_dir, gt_dir, token, "the GT folder")

    link = tmp_path / "link_to_gt"
    link.symlink_to(gt_dir, target_is_directory=True)
    _refused(capsys, ckpt, info, link, gt_dir, token, "a symlink to the GT folder")

    rel = tmp_path / "up"
    rel.mkdir()
    with monkeypatch.context() as m:
        m.chdir(rel)
        _refused(capsys, ckpt, info, Path("..") / "dgt" / "occ", gt_dir, token, "a relative path")

    file_link = tmp_path / "file_link"
    file_link.mkdir()
    (file_link / f"{token}.npy").symlink_to(gt_dir / f"{token}.npy")
    _refused(capsys, ckpt, info, file_link, gt_dir, token, "a symlinked output file")

    hard = tmp_path / "hard"
    hard.mkdir()
    os.link(gt_dir / f"{token}.npy", hard / f"{token}.npy")
    _refused(capsys, ckpt, info, hard, gt_dir, token, "a hard link")

    # the GT is intact: eval still scores the real GT, and a clean --out works
    rc, stdout, err = _cli(capsys, ["predict", "--checkpoint", str(ckpt), "--info", str(info),
                                    "--out", str(tmp_path / "pred"), "--no-png"])
    assert rc == 0 and "wrote 2 predictions" in stdout, err


def test_predict_refuses_an_out_over_an_image_or_lidar(ckpts, ds_copy, tmp_path, capsys):
    """Infos whose token equals an image's (or LiDAR file's) stem: the PNG / .npy would replace it."""
    rec = load_infos(ds_copy / "infos_val.pkl")[0]
    cam = rec.cameras[0]
    for target, out, what in ((Path(cam.image_path), Path(cam.image_path).parent, f"the {cam.name} image"),
                              (Path(rec.lidar_path), Path(rec.lidar_path).parent, "the LiDAR sweep")):
        rec2 = load_infos(ds_copy / "infos_val.pkl")[0]
        rec2.token = target.stem
        if target.suffix != ".png":  # make the output's name the input's: <token>.png or <token>.npy
            renamed = target.with_suffix(".png" if what.endswith("image") else ".npy")
            shutil.copy(target, renamed)
            target = renamed
            if what.endswith("image"):
                next(c for c in rec2.cameras if c.name == cam.name).image_path = str(target)
            else:
                rec2.lidar_path = str(target)
        info = tmp_path / f"one_{what.split()[-1]}.pkl"
        write_legacy_infos(info, [rec2])
        before = target.read_bytes()
        rc, _, err = _cli(capsys, ["predict", "--checkpoint", str(ckpts["synthetic"]), "--info", str(info),
                                   "--out", str(out)])
        line = one_line(err)
        assert rc == 1 and f"would replace {what} of sample {rec2.token} ({target})" in line, line
        assert target.read_bytes() == before


# ------------------------------------------------------------------------------------------- writers
def test_prediction_writers_map_labels_and_refuse_what_the_format_cannot_hold(tmp_path):
    from hybridocc.config import load_config
    from hybridocc.data.formats import write_label_volume, write_occ3d_semantics
    from hybridocc.engine.inference import write_prediction

    vol = np.zeros((2, 2, 2), dtype=np.uint8)
    vol[0, 0, 0], vol[1, 1, 1] = 17, 5
    write_prediction(tmp_path / "a.npz", vol, load_config("occ3d"))
    with np.load(tmp_path / "a.npz") as npz:
        sem = npz["semantics"]
    assert sem[0, 0, 0] == 0 and sem[1, 1, 1] == 5 and (sem == 17).sum() == 6  # others -> 0, free -> 17
    kitti = np.arange(8, dtype=np.uint8).reshape(2, 2, 2) + 12
    write_prediction(tmp_path / "a.label", kitti, load_config("semantickitti"))
    assert np.fromfile(tmp_path / "a.label", dtype="<u2").tolist() == [49, 50, 51, 70, 71, 72, 80, 81]
    assert np.array_equal(read_label_volume(tmp_path / "a.label", None, (2, 2, 2)), kitti)
    for write, path, bad, expected in ((write_label_volume, "b.label", 255, "label 255 at [0, 0, 0] is not a "
                                        "SemanticKITTI class (expected 0..19)"),
                                       (write_occ3d_semantics, "b.npz", 18, "'semantics' has values in [0, 18], "
                                        "expected 0..17")):
        arr = np.zeros((2, 2, 2), dtype=np.uint8)
        arr[0, 0, 0] = bad
        with pytest.raises(ValueError) as exc:
            write(tmp_path / path, arr)
        assert str(exc.value) == f"{tmp_path / path}: {expected}"
        assert not (tmp_path / path).exists() and not temp_files(tmp_path)


def test_viz_draws_each_prediction_format(ckpts, occ3d_infos, tmp_path, capsys):
    """viz reads what predict writes: the Occ3D .npz (its own shape) and a SemanticKITTI .label (the
    SemanticKITTI grid; another size is one line naming the file)."""
    from hybridocc.data.formats import write_label_volume

    occ_out = tmp_path / "occ"
    assert _cli(capsys, ["predict", "--checkpoint", str(ckpts["occ3d"]), "--info", str(occ3d_infos),
                         "--out", str(occ_out), "--no-png"])[0] == 0
    (npz,) = occ_out.glob("*.npz")
    kitti = np.zeros((256, 256, 32), dtype=np.uint8)
    kitti[:, :, 3], kitti[100:110, 100:105, 4:7] = 9, 1  # road, a car
    label = write_label_volume(tmp_path / "000000.label", kitti)
    for pred, dataset in ((npz, "occ3d"), (label, "semantickitti")):
        for ext in (".png", ".html"):
            out = tmp_path / f"{pred.suffix[1:]}{ext}"
            rc = cli.main(["viz", "--pred", str(pred), "--out", str(out), "--dataset", dataset])
            err = capsys.readouterr().err
            assert rc == 0 and out.stat().st_size > 1000, err
    assert '"car"' in (tmp_path / "label.html").read_text()
    small = write_label_volume(tmp_path / "small.label", kitti[:32, :32, :8])
    rc = cli.main(["viz", "--pred", str(small), "--out", str(tmp_path / "s.png"), "--dataset", "semantickitti"])
    line = one_line(capsys.readouterr().err)
    assert rc == 1 and str(small) in line and "expected 4194304 B" in line, line
