"""LiDAR bins, images, restricted unpickling, atomic writes."""

from __future__ import annotations

import collections
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from hybridocc.data.formats import (
    FormatError,
    UnsafePickleError,
    atomic_write,
    read_image_rgb,
    read_lidar_bin,
    safe_load_pickle,
    safe_loads,
    write_lidar_bin,
)

from tests.helpers.fixtures import KEYFRAME_JPG, KEYFRAME_LIDAR, SAMPLES_LOG

KITTI = "mini_kitti_dataset/dataset/sequences/08"


# ------------------------------------------------------------------------------------- LiDAR
def test_lidar_real_files(fixtures_dir: Path) -> None:
    pts = read_lidar_bin(fixtures_dir / KEYFRAME_LIDAR)
    assert pts.shape == (34688, 5) and pts.dtype == np.float32
    assert np.isfinite(pts).all() and np.abs(pts[:, :2]).max() < 150
    trunc = read_lidar_bin(fixtures_dir / "mmdetection3d/tests/data/nuscenes/samples/LIDAR_TOP/"
                           f"{SAMPLES_LOG}__LIDAR_TOP__1533201470948018.pcd.bin")
    assert trunc.shape == (100, 5)
    kitti = read_lidar_bin(fixtures_dir / KITTI / "velodyne/000000.bin", num_features=4)
    assert kitti.shape == (123389, 4) and 0 <= kitti[:, 3].min() and kitti[:, 3].max() < 1.0


def test_lidar_bad_size_and_missing(fixtures_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(FormatError) as err:
        read_lidar_bin(fixtures_dir / KEYFRAME_LIDAR, num_features=3)
    assert str(fixtures_dir / KEYFRAME_LIDAR) in str(err.value) and "not a multiple of 12 B" in str(err.value)
    with pytest.raises(FileNotFoundError, match=r"LiDAR file not found: .*gone.pcd.bin"):
        read_lidar_bin(tmp_path / "gone.pcd.bin")


def test_lidar_write_round_trip(tmp_path: Path) -> None:
    pts = np.random.default_rng(0).normal(size=(37, 5)).astype(np.float64)
    write_lidar_bin(tmp_path / "a" / "p.bin", pts)
    assert (tmp_path / "a" / "p.bin").stat().st_size == 37 * 5 * 4
    np.testing.assert_array_equal(read_lidar_bin(tmp_path / "a" / "p.bin"), pts.astype(np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        write_lidar_bin(tmp_path / "n.bin", np.full((2, 5), np.nan))
    with pytest.raises(ValueError, match=r"\(N, F\)"):
        write_lidar_bin(tmp_path / "n.bin", np.zeros(5))
    assert not (tmp_path / "n.bin").exists()


# ------------------------------------------------------------------------------------ images
def test_images_real(fixtures_dir: Path) -> None:
    img = read_image_rgb(fixtures_dir / KEYFRAME_JPG)
    assert img.shape == (900, 1600, 3) and img.dtype == np.uint8 and img.std() > 10
    png = read_image_rgb(fixtures_dir / KITTI / "image_2/000000.png")
    assert png.shape == (370, 1226, 3)


def test_images_missing_truncated_garbage(fixtures_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"image file not found: .*CAM_X.jpg"):
        read_image_rgb(tmp_path / "CAM_X.jpg")
    data = (fixtures_dir / KEYFRAME_JPG).read_bytes()
    (tmp_path / "trunc.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError) as err:
        read_image_rgb(tmp_path / "trunc.jpg")
    assert str(tmp_path / "trunc.jpg") in str(err.value) and "truncated" in str(err.value)
    png = (fixtures_dir / KITTI / "image_2/000000.png").read_bytes()
    (tmp_path / "trunc.png").write_bytes(png[: len(png) // 3])
    with pytest.raises(FormatError, match="trunc.png"):
        read_image_rgb(tmp_path / "trunc.png")
    (tmp_path / "junk.jpg").write_bytes(b"\x00" * 100)
    with pytest.raises(FormatError, match="junk.jpg: unreadable"):
        read_image_rgb(tmp_path / "junk.jpg")


# ------------------------------------------------------------------------------- safe pickle
class _Ordered(collections.OrderedDict):
    pass


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_safe_pickle_real_fixtures(fixtures_dir: Path) -> None:
    for p in sorted(fixtures_dir.rglob("*.pkl")):
        assert isinstance(safe_load_pickle(p), dict), p


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_safe_pickle_numpy_and_builtins(protocol: int) -> None:
    obj = {
        "a": np.arange(12, dtype=np.float64).reshape(3, 4), "s": np.array(["CAM_FRONT"], dtype="<U20"),
        "i": np.int64(7), "b": np.bool_(True), "t": (1, 2.5, None, b"xy", {3}, frozenset({4})), "z": [1j],
    }
    back = safe_loads(pickle.dumps(obj, protocol=protocol))
    np.testing.assert_array_equal(back["a"], obj["a"])
    assert back["s"].dtype == np.dtype("<U20") and back["i"] == 7 and back["b"]
    assert back["t"] == obj["t"] and back["z"] == [1j]


def test_safe_pickle_refuses_classes(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    cases = {
        "ordered.pkl": (_Ordered(a=1), "_Ordered"),
        "plain_ordered.pkl": (collections.OrderedDict(a=1), "collections.OrderedDict"),
        "system.pkl": (_Evil(marker), "system"),
    }
    for name, (obj, refused) in cases.items():
        p = tmp_path / name
        p.write_bytes(pickle.dumps(obj, protocol=2))
        with pytest.raises(UnsafePickleError) as err:
            safe_load_pickle(p)
        assert str(p) in str(err.value) and refused in str(err.value), name
    assert not marker.exists()
    evil_eval = b"cbuiltins\neval\n(S'1+1'\ntR."
    with pytest.raises(UnsafePickleError, match="builtins.eval"):
        safe_loads(evil_eval, source="inline")
    (tmp_path / "cut.pkl").write_bytes(pickle.dumps({"a": 1})[:-3])
    with pytest.raises(FormatError, match="cut.pkl: not a readable pickle"):
        safe_load_pickle(tmp_path / "cut.pkl")


# ----------------------------------------------------------------------------------- atomic
def test_atomic_write_keeps_old_file_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "f.bin"
    target.write_bytes(b"old")

    def fail(fh) -> None:
        fh.write(b"partial")
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        atomic_write(target, fail)
    assert target.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["f.bin"]
    atomic_write(target, lambda fh: fh.write(b"new"))
    assert target.read_bytes() == b"new" and [p.name for p in tmp_path.iterdir()] == ["f.bin"]
