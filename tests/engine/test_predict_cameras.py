"""``hybridocc predict --cameras cams.json`` on the real nuScenes key frame: the 6-camera JSON gives exactly the
``--info`` prediction, 1 and 3 cameras give what ``--info`` gives with those cameras, and every bad input is one
line naming the file and the field."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import hybridocc  # noqa: F401  (before timm / torchvision)
from hybridocc.cli import main as cli_main
from hybridocc.data.formats import read_surroundocc_npy
from hybridocc.data.batch import CAMERA_ORDER, Sample, collate
from hybridocc.data.formats.camera_rig import write_camera_rig
from hybridocc.engine.inference import infos_dataset, load_model
from tests.helpers.fixtures import KEYFRAME_PKL
from tests.helpers.predict import keyframe_cameras, rig_rows, tiny_checkpoint

GRID = (32, 32, 8)
CAMERAS_3 = ["CAM_FRONT", "CAM_FRONT_LEFT", "CAM_BACK"]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "nuscenes.pt", "nuscenes")


@pytest.fixture(scope="module")
def frame(fixtures_dir):
    return keyframe_cameras(fixtures_dir)


def _cli(capsys, args: list[str]) -> tuple[int, str, str]:
    rc = cli_main([*args, "--no-progress"])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _one_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


def _predict_info(capsys, ckpt: Path, pkl: Path, out: Path, *extra: str) -> np.ndarray:
    rc, stdout, err = _cli(capsys, ["predict", "--checkpoint", str(ckpt), "--info", str(pkl), "--out", str(out),
                                    "--no-png", *extra])
    assert rc == 0, err
    (npy,) = out.glob("*.npy")
    return read_surroundocc_npy(npy, GRID)


def _predict_cameras(capsys, ckpt: Path, cams: Path, out: Path, *extra: str) -> tuple[np.ndarray, str]:
    rc, stdout, err = _cli(capsys, ["predict", "--checkpoint", str(ckpt), "--cameras", str(cams), "--out", str(out),
                                    *extra])
    assert rc == 0, err
    return read_surroundocc_npy(out / f"{cams.stem}.npy", GRID), stdout


def test_six_cameras_equal_predict_info(ckpt, frame, fixtures_dir, tmp_path, capsys):
    expected = _predict_info(capsys, ckpt, fixtures_dir / KEYFRAME_PKL, tmp_path / "info")
    cams = write_camera_rig(tmp_path / "rig" / "frame.json", rig_rows(frame))
    got, stdout = _predict_cameras(capsys, ckpt, cams, tmp_path / "cams")
    assert "wrote 1 prediction (6 cameras: CAM_FRONT, " in stdout
    assert np.array_equal(got, expected) and (got > 0).any()
    for ext in (".png", ".html"):
        assert (tmp_path / "cams" / f"frame{ext}").stat().st_size > 1000
    assert "Prediction" in (tmp_path / "cams" / "frame.html").read_text()
    # the JSON's camera order does not matter: cameras follow the checkpoint's data.cameras
    shuffled = write_camera_rig(tmp_path / "rig" / "shuffled.json", rig_rows(frame)[::-1])
    again, _ = _predict_cameras(capsys, ckpt, shuffled, tmp_path / "shuffled", "--no-png", "--no-html")
    assert np.array_equal(again, expected)
    assert sorted(p.name for p in (tmp_path / "shuffled").iterdir()) == ["shuffled.npy"]


def test_images_relative_to_the_json_folder(ckpt, frame, tmp_path, capsys):
    rig = tmp_path / "my_rig"
    rows = rig_rows(frame, ["CAM_FRONT"])
    (rig / "img").mkdir(parents=True)
    shutil.copy(rows[0]["image"], rig / "img" / "front.jpg")
    rows[0]["image"] = "img/front.jpg"
    cams = write_camera_rig(rig / "cams.json", rows, token="my_frame")
    rc, stdout, err = _cli(capsys, ["predict", "--checkpoint", str(ckpt), "--cameras", str(cams),
                                    "--out", str(tmp_path / "out"), "--no-html"])
    assert rc == 0, err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["my_frame.npy", "my_frame.png"]


def _subset_reference(ckpt: Path, pkl: Path, names: list[str]) -> np.ndarray:
    """The infos sample cut down to ``names`` through a model whose first camera embeddings are those
    cameras' own (rows of every ``cams_embed`` moved up), the views in order, no camera_ids."""
    model, cfg, _ = load_model(ckpt)
    full = infos_dataset(cfg, pkl)[0]
    idx = sorted(cfg.data.cameras.index(n) for n in names)
    with torch.no_grad():
        embeds = [p for n, p in model.named_parameters() if n.endswith("cams_embed")]
        assert embeds
        for p in embeds:
            p[: len(idx)] = p[idx].clone()
        sub = Sample(images=full.images[idx], grid2img=full.grid2img[idx], cam2img=full.cam2img[idx],
                     grid2cam=full.grid2cam[idx], depth=full.depth[idx], voxels=None, mask_camera=None, meta=full.meta)
        return model(collate([sub])).labels()[0].numpy().astype(np.uint8)


@pytest.mark.parametrize("names", [["CAM_BACK"], CAMERAS_3], ids=["1cam", "3cams"])
def test_fewer_cameras_use_their_own_camera_embeddings(names, ckpt, frame, fixtures_dir, tmp_path, capsys):
    """A subset of the trained cameras: each is seen as itself (CAM_BACK alone is not taken for CAM_FRONT)."""
    cams = write_camera_rig(tmp_path / f"{len(names)}cams.json", rig_rows(frame, names))
    got, stdout = _predict_cameras(capsys, ckpt, cams, tmp_path / "cams", "--no-html")
    assert f"({len(names)} camera{'s' * (len(names) > 1)}: {', '.join(sorted(names, key=CAMERA_ORDER.index))})" in stdout
    assert (tmp_path / "cams" / f"{cams.stem}.png").is_file()
    assert np.array_equal(got, _subset_reference(ckpt, fixtures_dir / KEYFRAME_PKL, names))
    six = _predict_info(capsys, ckpt, fixtures_dir / KEYFRAME_PKL, tmp_path / "info6")
    assert not np.array_equal(got, six)  # the missing cameras do change the prediction


def test_unknown_camera_names_take_the_free_trained_cameras(ckpt, frame, tmp_path, capsys):
    rows = rig_rows(frame, ["CAM_FRONT", "CAM_BACK"])
    rows[1]["name"] = "rear_cam"
    cams = write_camera_rig(tmp_path / "named.json", rows)
    _, stdout = _predict_cameras(capsys, ckpt, cams, tmp_path / "out", "--no-png", "--no-html")
    assert "(2 cameras: CAM_FRONT, rear_cam as CAM_FRONT_RIGHT)" in stdout
    seven = rig_rows(frame) + [dict(rig_rows(frame, ["CAM_FRONT"])[0], name="extra")]
    path = write_camera_rig(tmp_path / "seven.json", seven)
    rc, _, err = _cli(capsys, ["predict", "--checkpoint", str(ckpt), "--cameras", str(path), "--out", str(tmp_path / "o7")])
    line = _one_line(err)
    assert rc == 1 and f"{path}: 7 cameras, but the model was trained with 6" in line and "give at most 6" in line


# ------------------------------------------------------------------------------------------ bad inputs
def _rows(frame) -> list[dict]:
    return [{k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in r.items()} for r in rig_rows(frame, CAMERAS_3)]


def _bad_cases(frame, tmp: Path) -> dict[str, tuple[str | bytes, str]]:
    """name -> (file content, text the error line must hold besides the file name)."""
    def doc(mutate) -> str:
        rows = _rows(frame)
        data = {"cameras": rows}
        mutate(data, rows)
        return json.dumps(data)

    w, h = 1600, 900
    return {
        "bad_json": ('{"cameras": [{"name": "CAM_FRONT",', "not valid JSON"),
        "not_utf8": (b"\xff\xfe{}", "not UTF-8"),
        "top_not_object": ("[1, 2]", "expected a JSON object"),
        "no_cameras_key": ('{"camera": []}', "missing key 'cameras'"),
        "empty_cameras": ('{"cameras": []}', "'cameras' must be a non-empty list"),
        "camera_not_object": (doc(lambda d, r: r.__setitem__(1, "CAM_FRONT")), "cameras[1]: expected an object"),
        "missing_intrinsics": (doc(lambda d, r: r[1].pop("intrinsics")), "cameras[1]: missing key 'intrinsics'"),
        "missing_cam2grid": (doc(lambda d, r: r[2].pop("cam2grid")), "cameras[2]: missing key 'cam2grid'"),
        "k_wrong_shape": (doc(lambda d, r: r[0].__setitem__("intrinsics", r[0]["intrinsics"][:2])),
                          "cameras[0].intrinsics: expected a 3x3 list"),
        "pose_wrong_shape": (doc(lambda d, r: r[1].__setitem__("cam2grid", r[1]["cam2grid"][:3])),
                             "cameras[1].cam2grid: expected a 4x4 list"),
        "k_string": (doc(lambda d, r: r[0]["intrinsics"][0].__setitem__(0, "1266")),
                     "cameras[0].intrinsics: expected numbers only"),
        "pose_not_rigid": (doc(lambda d, r: r[2]["cam2grid"][0].__setitem__(0, 2.0)),
                           "cameras[2].cam2grid rotation: not a rotation matrix"),
        "duplicate_name": (doc(lambda d, r: r[2].__setitem__("name", "CAM_FRONT")),
                           "cameras[2].name: 'CAM_FRONT' is also the name of cameras[0]"),
        "missing_image": (doc(lambda d, r: r[1].__setitem__("image", "no_such.jpg")),
                          f"cameras[1].image: image file not found: {tmp / 'no_such.jpg'}"),
        "not_an_image": (doc(lambda d, r: r[0].__setitem__("image", "bad.jpg")), "cameras[0].image: "),
        "principal_point_outside": (doc(lambda d, r: r[1]["intrinsics"][0].__setitem__(2, 2 * w)),
                                    f"cameras[1].intrinsics (for the {w}x{h} image"),
        "focal_wrong_units": (doc(lambda d, r: r[0]["intrinsics"][1].__setitem__(1, 1.2664)),
                              "cameras[0].intrinsics (for the 1600x900 image"),
        "unsafe_token": (doc(lambda d, r: d.__setitem__("token", "../up")), "not a safe file name"),
    }


def test_bad_camera_files_give_one_line_each(ckpt, frame, tmp_path, capsys):
    (tmp_path / "bad.jpg").write_bytes(b"not a jpeg")
    for name, (content, expected) in _bad_cases(frame, tmp_path).items():
        path = tmp_path / f"{name}.json"
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
        out = tmp_path / f"out_{name}"
        rc, stdout, err = _cli(capsys, ["predict", "--checkpoint", str(ckpt), "--cameras", str(path),
                                        "--out", str(out)])
        line = _one_line(err)
        assert rc == 1 and line.startswith("hybridocc predict: error: "), (name, err)
        assert str(path) in line and expected in line, (name, line)
        assert not out.exists(), name


def test_info_and_cameras_are_exclusive_and_one_is_required(ckpt, tmp_path, capsys):
    for extra in (["--info", "a.pkl", "--cameras", "c.json"], []):
        with pytest.raises(SystemExit) as exc:
            cli_main(["predict", "--checkpoint", str(ckpt), "--out", str(tmp_path / "o"), *extra])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert ("not allowed with argument" in err) if extra else ("one of the arguments --info --cameras" in err)


def test_out_that_would_replace_an_image_is_refused(ckpt, frame, tmp_path, capsys):
    """A token equal to an image's stem, written into the images' folder: the PNG would replace the image."""
    rows = rig_rows(frame, ["CAM_FRONT"])
    shutil.copy(rows[0]["image"], tmp_path / "front.png")
    rows[0]["image"] = "front.png"
    cams = write_camera_rig(tmp_path / "front.json", rows)
    before = (tmp_path / "front.png").read_bytes()
    rc, _, err = _cli(capsys, ["predict", "--checkpoint", str(ckpt), "--cameras", str(cams), "--out", str(tmp_path)])
    line = _one_line(err)
    assert rc == 1 and f"would replace the CAM_FRONT image of sample front ({tmp_path / 'front.png'})" in line, line
    assert (tmp_path / "front.png").read_bytes() == before and not (tmp_path / "front.npy").exists()
