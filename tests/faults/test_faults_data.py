"""Fault injection on data files of every kind, through ``hybridocc check-data``.

Each case corrupts ONE file of a tmp copy (synthetic benchmark, or a layout built from the real
fixtures), runs the CLI and asserts: exit code, an ``error:`` (or ``warning:``) line naming the file and
the problem, no traceback; then restores the file and asserts that a correct run works again.
"""

from __future__ import annotations

import io
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

import hybridocc  # noqa: F401
from hybridocc import cli
from hybridocc.data.formats import load_infos, write_legacy_infos
from hybridocc.synth import generate_dataset

from tests.helpers.fixtures import KEYFRAME_DIR, KEYFRAME_PKL

pytestmark = pytest.mark.faults

OCC3D_NPZ = "occ3d_cvpr2023/data/29796060110c4163b07f06eff4af0753/labels.npz"
KITTI_SEQ = "mini_kitti_dataset/dataset/sequences/08"
KITTI_CALIB_TR = "VoxFormer/preprocess/data_odometry_calib/sequences/08/calib.txt"


class _Exploit:
    def __reduce__(self):
        return (os.system, ("echo pwned > /tmp/hybridocc_faults_pwned",))


def _npy_bytes(arr: np.ndarray, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=allow_pickle)
    return buf.getvalue()


def _npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


# ------------------------------------------------------------------------------- data roots
@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root, 1, 1, seed=3, progress=False)
    return root


@pytest.fixture(scope="module")
def occ3d(tmp_path_factory, fixtures_dir: Path) -> Path:
    root = tmp_path_factory.mktemp("occ3d")
    shutil.copy(fixtures_dir / OCC3D_NPZ, root / "labels.npz")
    (rec,) = load_infos(fixtures_dir / KEYFRAME_PKL, fixtures_dir / KEYFRAME_DIR)
    rec.occ_path = str(root / "labels.npz")
    write_legacy_infos(root / "occ3d_infos_val.pkl", [rec])
    return root


@pytest.fixture(scope="module")
def kitti(tmp_path_factory, fixtures_dir: Path) -> Path:
    root = tmp_path_factory.mktemp("kitti")
    seq = root / "sequences" / "08"
    for sub in ("image_2", "velodyne", "voxels"):
        (seq / sub).mkdir(parents=True)
    src = fixtures_dir / KITTI_SEQ
    shutil.copy(src / "image_2/000000.png", seq / "image_2/000000.png")
    shutil.copy(src / "velodyne/000000.bin", seq / "velodyne/000000.bin")
    shutil.copy(src / "voxels/000000.invalid", seq / "voxels/000000.invalid")
    shutil.copy(fixtures_dir / KITTI_CALIB_TR, seq / "calib.txt")
    labels = np.zeros((256, 256, 32), dtype="<u2")
    labels[:, :, 5] = 40  # road
    labels[100:120, 100:120, 6:10] = 10  # car
    labels.tofile(seq / "voxels/000000.label")
    return root


def _synth_file(root: Path, kind: str) -> Path:
    info = pickle.loads((root / "infos_val.pkl").read_bytes())["infos"][0]
    return root / {"infos": "infos_val.pkl", "image": info["cams"]["CAM_FRONT_LEFT"]["data_path"],
                   "lidar": info["lidar_path"], "gt": info["occ_path"]}[kind]


SYNTH_ARGS = ("--preset", "synthetic", "--split", "val")
OCC3D_ARGS = ("--preset", "occ3d", "--split", "val", "--quick")
KITTI_ARGS = ("--preset", "semantickitti", "--split", "val")


def _run(capsys, root: Path, args) -> tuple[int, str]:
    rc = cli.main(["check-data", *args, "--data", str(root)])
    cap = capsys.readouterr()
    out = cap.out + cap.err
    assert "Traceback" not in out, out
    return rc, out


def _inject(capsys, root: Path, args, path: Path, new: bytes | None, rc_want: int, expected: str,
            level: str = "error") -> None:
    """Replace ``path`` by ``new`` (None = delete it), check the run, restore, check a clean run."""
    original = path.read_bytes()
    try:
        if new is None:
            path.unlink()
        else:
            path.write_bytes(new)
        rc, out = _run(capsys, root, args)
        lines = [ln for ln in out.splitlines() if ln.startswith(f"{level}: ")]
        assert rc == rc_want, out
        assert len([ln for ln in out.splitlines() if ln.startswith("error: ")]) == (1 if rc_want else 0), out
        assert any(path.name in ln and expected in ln for ln in lines), out
    finally:
        path.write_bytes(original)
    rc, out = _run(capsys, root, args)
    assert rc == 0 and "error: " not in out, out


# -------------------------------------------------------------------- synthetic: every file kind
def _infos_edit(edit):
    def make(orig: bytes) -> bytes:
        payload = pickle.loads(orig)
        edit(payload["infos"][0])
        return pickle.dumps(payload, protocol=4)

    return make


def _cam(info: dict) -> dict:
    return info["cams"]["CAM_FRONT"]


GARBAGE = bytes(range(256)) * 7 + b"\x01\x02\x03"

SYNTH_CASES = [
    # infos pkl
    ("infos", "missing", None, 1, "not found"),
    ("infos", "zero-byte", lambda b: b"", 1, "empty file (0 bytes)"),
    ("infos", "truncated", lambda b: b[: len(b) // 2], 1, "not a readable pickle"),
    ("infos", "garbage", lambda b: GARBAGE, 1, "infos_val.pkl"),
    ("infos", "exploit", lambda b: pickle.dumps({"infos": [_Exploit()]}), 1, "system"),
    ("infos", "wrong structure", lambda b: pickle.dumps([1, 2, 3]), 1, "not a nuScenes info pkl"),
    ("infos", "NaN intrinsics", _infos_edit(lambda i: _cam(i)["cam_intrinsic"].__setitem__((0, 0), np.nan)), 1,
     "non-finite"),
    ("infos", "inf translation", _infos_edit(lambda i: _cam(i)["sensor2lidar_translation"].__setitem__(0, np.inf)), 1,
     "non-finite"),
    ("infos", "wrong shape", _infos_edit(lambda i: _cam(i).update(sensor2lidar_rotation=np.eye(2))), 1,
     "expected shape (3, 3)"),
    ("infos", "wrong dtype", _infos_edit(lambda i: _cam(i).update(cam_intrinsic=np.array([["a"] * 3] * 3))), 1,
     "numeric"),
    ("infos", "reflection", _infos_edit(lambda i: _cam(i).update(
        sensor2lidar_rotation=_cam(i)["sensor2lidar_rotation"] @ np.diag([1.0, -1.0, 1.0]))), 1, "reflection"),
    ("infos", "negative fx", _infos_edit(lambda i: _cam(i)["cam_intrinsic"].__setitem__((0, 0), -5.0)), 1,
     "fx = -5"),
    ("infos", "empty token", _infos_edit(lambda i: i.update(token="")), 1, "empty token"),
    # camera image
    ("image", "missing", None, 1, "image file not found"),
    ("image", "zero-byte", lambda b: b"", 1, "unreadable or truncated image"),
    ("image", "truncated", lambda b: b[: len(b) // 2], 1, "unreadable or truncated image"),
    ("image", "garbage", lambda b: GARBAGE, 1, "unreadable or truncated image"),
    # LiDAR sweep
    ("lidar", "missing", None, 1, "LiDAR file not found"),
    ("lidar", "truncated", lambda b: b[:-7], 1, "not a multiple of 20 B"),
    ("lidar", "garbage", lambda b: GARBAGE, 1, "not a multiple of 20 B"),
    ("lidar", "zero-byte (empty sweep)", lambda b: b"", 0, "empty LiDAR sweep"),
    ("lidar", "NaN points", lambda b: np.concatenate([np.frombuffer(b, "<f4")[:-50],
                                                        np.full(50, np.nan, "<f4")]).tobytes(), 0, "non-finite"),
    ("lidar", "4 features, size a multiple of 20", lambda b: np.frombuffer(b, "<f4").reshape(-1, 5)[:10000, :4]
     .tobytes(), 0, "data.lidar_dims"),
    # SurroundOcc GT
    ("gt", "missing", None, 1, "ground-truth file not found"),
    ("gt", "zero-byte", lambda b: b"", 1, "not a readable .npy"),
    ("gt", "truncated", lambda b: b[: len(b) // 2], 1, "not a readable .npy"),
    ("gt", "garbage", lambda b: GARBAGE, 1, "not a readable .npy"),
    ("gt", "exploit (object array)", lambda b: _npy_bytes(np.array([_Exploit()], dtype=object), True), 1,
     "pickles are refused"),
    ("gt", "NaN", lambda b: _npy_bytes(np.array([[1, 2, 3, 4], [np.nan, 0, 0, 1]])), 1, "non-finite"),
    ("gt", "wrong shape", lambda b: _npy_bytes(np.zeros((5, 3), np.int64)), 1, "expected 4 columns"),
    ("gt", "wrong dtype", lambda b: _npy_bytes(np.array([["1", "2", "3", "4"]])), 1, "expected integer values"),
    ("gt", "index beyond the grid", lambda b: _npy_bytes(np.array([[64, 0, 0, 4]])), 1, "outside the grid"),
    ("gt", "label beyond the classes", lambda b: _npy_bytes(np.array([[1, 1, 1, 40]])), 1, "outside the class set"),
    ("gt", "npz under a .npy name", lambda b: _npz_bytes(a=np.zeros(3)), 1, "npz archive"),
]


@pytest.mark.parametrize("kind, fault, make, rc, expected", SYNTH_CASES,
                         ids=[f"{k}-{f}" for k, f, *_ in SYNTH_CASES])
def test_synthetic_fault(synth: Path, capsys, kind, fault, make, rc, expected) -> None:
    path = _synth_file(synth, kind)
    new = None if make is None else make(path.read_bytes())
    _inject(capsys, synth, SYNTH_ARGS, path, new, rc, expected, "error" if rc else "warning")
    assert not Path("/tmp/hybridocc_faults_pwned").exists()


# --------------------------------------------------------------------------- Occ3D labels.npz
_SHAPE = (200, 200, 16)
_OK = np.zeros(_SHAPE, np.uint8)

OCC3D_CASES = [
    ("missing", None, "Occ3D labels file not found"),
    ("zero-byte", b"", "not a readable .npz"),
    ("garbage", GARBAGE, "not a readable .npz"),
    ("npy named labels.npz", _npy_bytes(_OK), "single array"),
    ("missing key", _npz_bytes(semantics=_OK, mask_lidar=_OK), "missing key(s) ['mask_camera']"),
    ("wrong shape", _npz_bytes(semantics=np.zeros((200, 200, 8), np.uint8), mask_lidar=_OK, mask_camera=_OK),
     "has shape (200, 200, 8)"),
    ("wrong dtype", _npz_bytes(semantics=_OK.astype(np.float32), mask_lidar=_OK, mask_camera=_OK), "dtype float32"),
    ("values out of range", _npz_bytes(semantics=np.full(_SHAPE, 30, np.uint8), mask_lidar=_OK, mask_camera=_OK),
     "expected 0..17"),
    ("exploit (object array)", _npz_bytes(semantics=np.array([_Exploit()], dtype=object), mask_lidar=_OK,
                                          mask_camera=_OK), "semantics"),
]


@pytest.mark.parametrize("fault, new, expected", OCC3D_CASES, ids=[c[0] for c in OCC3D_CASES])
def test_occ3d_fault(occ3d: Path, capsys, fault, new, expected) -> None:
    _inject(capsys, occ3d, OCC3D_ARGS, occ3d / "labels.npz", new, 1, expected)


def test_occ3d_truncated(occ3d: Path, capsys) -> None:
    path = occ3d / "labels.npz"
    _inject(capsys, occ3d, OCC3D_ARGS, path, path.read_bytes()[:-200], 1, "not a readable .npz")


# ------------------------------------------------------------------------------ SemanticKITTI
def _calib_edit(edit):
    def make(orig: bytes) -> bytes:
        return "\n".join(edit(ln) for ln in orig.decode().splitlines()).encode() + b"\n"

    return make


KITTI_CASES = [
    ("calib.txt", "missing", None, "calibration file not found"),
    ("calib.txt", "no Tr", _calib_edit(lambda ln: "" if ln.startswith("Tr") else ln), "no 'Tr' entry"),
    ("calib.txt", "binary garbage", lambda b: GARBAGE, "not a text calibration file"),
    ("calib.txt", "text garbage", lambda b: b"hello world\n" + b, "is not 'KEY: values'"),
    ("calib.txt", "NaN", _calib_edit(lambda ln: "P2: nan " + " ".join(ln.split()[2:]) if ln.startswith("P2") else ln),
     "'P2' contains non-finite values"),
    ("calib.txt", "scaled Tr", _calib_edit(lambda ln: "Tr: " + " ".join(str(2 * float(v)) for v in ln.split()[1:])
                                           if ln.startswith("Tr") else ln), "not a rotation"),
    ("velodyne/000000.bin", "truncated", lambda b: b[:-5], "not a multiple of 16 B"),
    ("velodyne/000000.bin", "missing", None, "LiDAR file not found"),
    ("image_2/000000.png", "garbage", lambda b: GARBAGE, "unreadable or truncated image"),
    ("voxels/000000.label", "truncated", lambda b: b[:1000], "label volume has 1000 B"),
    ("voxels/000000.invalid", "zero-byte", lambda b: b"", "packed voxel file has 0 B"),
]


@pytest.mark.parametrize("name, fault, make, expected", KITTI_CASES, ids=[f"{c[0]}-{c[1]}" for c in KITTI_CASES])
def test_kitti_fault(kitti: Path, capsys, name, fault, make, expected) -> None:
    path = kitti / "sequences" / "08" / name
    new = None if make is None else make(path.read_bytes())
    _inject(capsys, kitti, KITTI_ARGS, path, new, 1, expected)
