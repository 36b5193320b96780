"""HTML viewer: face culling vs a slow reference, embedded data round trip, offline, size bound; viz_main."""

from __future__ import annotations

import base64
import json
import re
import time
from pathlib import Path

import numpy as np
import pytest

from hybridocc.geometry.grid import VoxelGrid
from hybridocc.viz.viewer import _load_labels, exposed_faces, viz_main, write_html_viewer

FACE_STEPS = [(-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, -1), (0, 0, 1)]


def page_data(path: Path) -> dict:
    text = path.read_text(encoding="utf-8")
    (blob,) = re.findall(r'<script type="application/json" id="viewer-data">(.*?)</script>', text, re.S)
    return json.loads(blob)


def decode(vol: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """-> (xyz (n, 3), labels (n,), faces (n,)) from the page record, as the page's JavaScript reads it."""
    raw = np.frombuffer(base64.b64decode(vol["data"]), dtype=np.uint8)
    n, cb = vol["n"], vol["coordBytes"]
    assert raw.size == n * (3 * cb + 2)
    dt = np.dtype("<u2") if cb == 2 else np.dtype(np.uint8)
    xyz = np.stack([np.frombuffer(raw[i * n * cb:(i + 1) * n * cb].tobytes(), dtype=dt) for i in range(3)], 1)
    return xyz.astype(np.int64), raw[3 * n * cb: 3 * n * cb + n], raw[3 * n * cb + n:]


def faces_reference(vol: np.ndarray) -> np.ndarray:
    drawn = (vol != 0) & (vol != 255)
    out = np.zeros(vol.shape, dtype=np.uint8)
    for x, y, z in np.argwhere(drawn):
        for f, (dx, dy, dz) in enumerate(FACE_STEPS):
            n = (x + dx, y + dy, z + dz)
            inside = all(0 <= n[a] < vol.shape[a] for a in range(3))
            if not inside or not drawn[n]:
                out[x, y, z] |= 1 << f
    return out


def test_exposed_faces_reference():
    rng = np.random.default_rng(0)
    vol = rng.choice(np.array([0, 0, 255, 4, 11, 16], dtype=np.uint8), size=(6, 5, 4))
    assert (exposed_faces(vol) == faces_reference(vol)).all()


def test_hidden_voxels_culled(tmp_path):
    vol = np.zeros((7, 7, 7), dtype=np.uint8)
    vol[1:6, 1:6, 1:6] = 15
    data = page_data(write_html_viewer(tmp_path / "v.html", {"cube": vol}, (1, 1, 1), (0, 0, 0)))
    (rec,) = data["volumes"]
    assert rec["occupied"] == 125 and rec["n"] == 125 - 27  # the 3x3x3 core is hidden
    vol[3, 3, 3] = 255  # an ignore voxel is not drawn, so it uncovers its 6 neighbours
    data = page_data(write_html_viewer(tmp_path / "v.html", {"cube": vol}, (1, 1, 1), (0, 0, 0)))
    assert data["volumes"][0]["n"] == 98 + 6 and data["volumes"][0]["occupied"] == 124


def test_embedded_data_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    gt = rng.choice(np.array([0, 0, 0, 255, 1, 4, 17], dtype=np.uint8), size=(12, 9, 5))
    pred = np.roll(gt, 1, axis=0)
    path = write_html_viewer(tmp_path / "v.html", {"GT": gt, "Prediction": pred}, (0.4, 0.4, 0.4),
                             (-40, -40, -1), dataset="occ3d", title="round trip")
    data = page_data(path)
    assert data["shape"] == [12, 9, 5] and data["voxelSize"] == [0.4] * 3 and data["origin"] == [-40, -40, -1]
    assert data["forward"] == "x" and data["classes"][17] == "others" and len(data["colors"]) == 18
    assert [v["name"] for v in data["volumes"]] == ["GT", "Prediction"]
    for vol, rec in zip((gt, pred), data["volumes"]):
        ref = faces_reference(vol)
        xyz, lab, faces = decode(rec)
        assert sorted(map(tuple, xyz.tolist())) == sorted(map(tuple, np.argwhere(ref > 0).tolist()))
        assert (lab == vol[tuple(xyz.T)]).all() and (faces == ref[tuple(xyz.T)]).all()
        classes, counts = np.unique(vol[(vol != 0) & (vol != 255)], return_counts=True)
        assert rec["classCounts"] == {str(c): int(k) for c, k in zip(classes, counts)}


def test_uint16_coordinates(tmp_path):
    vol = np.zeros((300, 2, 2), dtype=np.uint8)
    vol[299, 1, 1] = 3
    rec = page_data(write_html_viewer(tmp_path / "v.html", {"a": vol}, (1, 1, 1), (0, 0, 0)))["volumes"][0]
    xyz, lab, _ = decode(rec)
    assert rec["coordBytes"] == 2 and xyz.tolist() == [[299, 1, 1]] and lab.tolist() == [3]


def synthetic_scene(seed: int) -> np.ndarray:
    """A dense-ish 200x200x16 street: ground slab, buildings, trees, cars; ~60k occupied voxels."""
    rng = np.random.default_rng(seed)
    vol = np.zeros((200, 200, 16), dtype=np.uint8)
    vol[:, :, 2] = 14
    vol[80:120, :, 2] = 11
    vol[70:80, :, 2] = vol[120:130, :, 2] = 13
    for _ in range(30):  # buildings
        x, y = rng.integers(0, 60), rng.integers(0, 190)
        x = x if rng.random() < 0.5 else 140 + x
        vol[x:x + 8, y:y + 8, 3:3 + rng.integers(4, 12)] = 15
    for _ in range(40):  # cars on the road
        x, y = rng.integers(82, 115), rng.integers(0, 192)
        vol[x:x + 4, y:y + 8, 3:5] = 4
    noise = rng.random(vol.shape) < 0.01
    vol[noise & (vol == 0)] = 16
    vol[rng.random(vol.shape) < 0.003] = 255
    return vol


def test_big_scene_size_and_offline(tmp_path):
    gt = synthetic_scene(0)
    pred = gt.copy()
    rng = np.random.default_rng(9)
    flip = rng.random(gt.shape) < 0.01
    pred[flip] = rng.choice(np.array([0, 4, 11, 16], dtype=np.uint8), size=int(flip.sum()))
    occupied = [int(((v != 0) & (v != 255)).sum()) for v in (gt, pred)]
    assert all(50_000 <= n <= 80_000 for n in occupied), occupied
    t0 = time.perf_counter()
    path = write_html_viewer(tmp_path / "scene.html", {"GT": gt, "Prediction": pred}, (0.5, 0.5, 0.5),
                             (-50, -50, -5), title="big </script><b>scene</b>")
    seconds = time.perf_counter() - t0
    size = path.stat().st_size
    assert size <= 10 * 1024 * 1024, f"{size} bytes"
    assert seconds < 5.0
    text = path.read_text(encoding="utf-8")
    assert "http://" not in text and "https://" not in text
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:|//|ftp:|data:)""", text, re.I)
    for needle in ("<link", "@import", "url(", "fetch(", "XMLHttpRequest", "import("):
        assert needle not in text
    assert text.count("</script>") == 2  # the title cannot close a script element
    assert "<b>scene</b>" not in text
    data = page_data(path)
    assert data["title"] == "big </script><b>scene</b>"
    assert [v["occupied"] for v in data["volumes"]] == occupied
    assert all(v["n"] < v["occupied"] for v in data["volumes"])  # interior culled
    print(f"viewer: {size / 1e6:.2f} MB, {seconds:.2f} s, drawn {[v['n'] for v in data['volumes']]} of {occupied}")


def test_viewer_bad_inputs(tmp_path):
    v = np.zeros((4, 4, 2), np.uint8)
    with pytest.raises(ValueError, match="non-empty dict"):
        write_html_viewer(tmp_path / "v.html", {}, (1, 1, 1), (0, 0, 0))
    with pytest.raises(ValueError, match="share one shape"):
        write_html_viewer(tmp_path / "v.html", {"a": v, "b": np.zeros((4, 4, 3), np.uint8)}, (1, 1, 1), (0, 0, 0))
    with pytest.raises(ValueError, match="holds labels \\[17\\]"):
        write_html_viewer(tmp_path / "v.html", {"a": v + 17}, (1, 1, 1), (0, 0, 0), dataset="nuscenes")
    with pytest.raises(ValueError, match="voxel_size"):
        write_html_viewer(tmp_path / "v.html", {"a": v}, (1, 0, 1), (0, 0, 0))
    with pytest.raises(ValueError, match="origin"):
        write_html_viewer(tmp_path / "v.html", {"a": v}, (1, 1, 1), (0, 0))
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------------------------ viz_main
def rows_of(vol: np.ndarray) -> np.ndarray:
    idx = np.argwhere(vol > 0)
    return np.concatenate([idx, vol[tuple(idx.T)][:, None]], axis=1).astype(np.int64)


def test_load_labels(tmp_path):
    rows = np.array([[0, 0, 0, 4], [1, 2, 3, 0], [3, 1, 1, 16]], dtype=np.int64)  # label 0 = noise
    np.save(tmp_path / "rows.npy", rows)
    vol = _load_labels(tmp_path / "rows.npy", (4, 3, 4))
    assert vol.dtype == np.uint8 and vol.shape == (4, 3, 4) and int((vol > 0).sum()) == 3
    assert vol[0, 0, 0] == 4 and vol[1, 2, 3] == 255 and vol[3, 1, 1] == 16
    np.save(tmp_path / "rowsf.npy", rows.astype(np.float32))
    assert (_load_labels(tmp_path / "rowsf.npy", (4, 3, 4)) == vol).all()
    np.save(tmp_path / "dense.npy", vol.astype(np.float32))  # MonoScene-style dense float labels
    assert (_load_labels(tmp_path / "dense.npy", None) == vol).all()
    with pytest.raises(ValueError, match="outside the grid"):
        _load_labels(tmp_path / "rows.npy", (3, 3, 4))
    with pytest.raises(ValueError, match="need the grid shape"):
        _load_labels(tmp_path / "rows.npy", None)
    with pytest.raises(ValueError, match="expected \\(5, 3, 4\\)"):
        _load_labels(tmp_path / "dense.npy", (5, 3, 4))
    with pytest.raises(FileNotFoundError):
        _load_labels(tmp_path / "missing.npy", None)
    np.save(tmp_path / "bad.npy", np.zeros((5, 3)))
    with pytest.raises(ValueError, match="rows \\(N, 4\\)"):
        _load_labels(tmp_path / "bad.npy", None)


def test_viz_main_png_and_html(tmp_path):
    gt = np.zeros((200, 200, 16), np.uint8)
    gt[:, :, 3] = 11
    gt[100:110, 150:160, 4:6] = 4
    pred = gt.copy()
    pred[100:110, 150:160, 4:6] = 10
    np.save(tmp_path / "gt.npy", rows_of(gt))
    np.save(tmp_path / "pred.npy", rows_of(pred))
    png = viz_main(tmp_path / "pred.npy", tmp_path / "gt.npy", tmp_path / "out" / "cmp.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    html = viz_main(tmp_path / "pred.npy", tmp_path / "gt.npy", tmp_path / "out" / "cmp.html")
    data = page_data(html)
    assert [v["name"] for v in data["volumes"]] == ["GT", "Prediction"]
    assert data["voxelSize"] == [0.5] * 3 and data["origin"] == [-50, -50, -5] and data["forward"] == "y"
    assert data["volumes"][1]["classCounts"]["10"] == 200
    alone = page_data(viz_main(tmp_path / "pred.npy", None, tmp_path / "pred.html"))
    assert [v["name"] for v in alone["volumes"]] == ["Prediction"]
    with pytest.raises(ValueError, match=r"\.png .*\.html"):
        viz_main(tmp_path / "pred.npy", None, tmp_path / "pred.jpg")
    with pytest.raises(FileNotFoundError):
        viz_main(tmp_path / "nope.npy", None, tmp_path / "x.png")


def test_viz_main_synthetic_grid(tmp_path):
    grid = VoxelGrid((-25.6, -25.6, -2.4), (25.6, 25.6, 4.0), (64, 64, 8))
    vol = np.zeros(grid.shape, np.uint8)
    vol[:, :, 0] = 11
    np.save(tmp_path / "p.npy", rows_of(vol))
    with pytest.raises(ValueError, match="grid"):
        viz_main(tmp_path / "p.npy", None, tmp_path / "p.html", dataset="synthetic")
    data = page_data(viz_main(tmp_path / "p.npy", None, tmp_path / "p.html", dataset="synthetic", grid=grid))
    assert data["shape"] == [64, 64, 8] and np.allclose(data["voxelSize"], 0.8)
