"""PNG panels: valid non-blank files, the top-most BEV rule, front-up orientation, camera layout, atomic writes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from hybridocc.viz.colors import palette
from hybridocc.viz.panels import (
    bev_semantic_map,
    bev_to_image,
    save_bev_comparison,
    save_camera_grid,
    save_depth_comparison,
    save_learning_curve,
    save_scene_panel,
    save_sparse_queries,
    sparse_query_counts,
)

NUSCENES_ORDER = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]


def read_png(path: Path) -> np.ndarray:
    """Opens, verifies and checks a PNG is not blank; returns (H, W, 3) uint8."""
    with Image.open(path) as im:
        assert im.format == "PNG"
        im.verify()
    with Image.open(path) as im:
        rgb = np.asarray(im.convert("RGB"))
    assert rgb.shape[0] >= 200 and rgb.shape[1] >= 200
    assert rgb.std() > 0
    assert colour_count(rgb) > 10
    return rgb


def colour_count(rgb: np.ndarray) -> int:
    """Distinct colours of an (H, W, 3) uint8 image: each pixel packed into one 24-bit integer (np.unique of
    the rows with axis=0 sorts them as records, many times slower on a multi-megapixel panel)."""
    px = rgb.reshape(-1, 3).astype(np.uint32)
    return len(np.unique((px[:, 0] << 16) | (px[:, 1] << 8) | px[:, 2]))


def colour_median(rgb: np.ndarray, colour) -> tuple[float, float]:
    rows, cols = np.nonzero((rgb == np.asarray(colour, dtype=np.uint8)).all(-1))
    assert len(rows) > 50, f"colour {colour} barely drawn ({len(rows)} px)"
    return float(np.median(rows)), float(np.median(cols))


def no_temp_files(folder: Path) -> None:
    assert not [p.name for p in folder.iterdir() if p.name.endswith(".tmp")]


# ----------------------------------------------------------------------------------- BEV rule
def bev_reference(vol: np.ndarray) -> np.ndarray:
    out = np.zeros(vol.shape[:2], dtype=np.uint8)
    for x in range(vol.shape[0]):
        for y in range(vol.shape[1]):
            col = vol[x, y]
            real = [z for z in range(vol.shape[2]) if col[z] not in (0, 255)]
            out[x, y] = col[max(real)] if real else (255 if (col == 255).any() else 0)
    return out


def test_bev_top_most_hand_made():
    vol = np.zeros((2, 3, 6), dtype=np.uint8)
    vol[0, 0, 0], vol[0, 0, 2] = 11, 4        # car above road -> car
    vol[0, 1, 5], vol[0, 1, 1] = 255, 16      # ignore above vegetation -> vegetation (ignore skipped)
    vol[0, 2, 3] = 255                        # ignore only -> 255
    vol[1, 0, 0], vol[1, 0, 5] = 13, 15       # sidewalk at z0, manmade on top -> manmade
    # vol[1, 1] and vol[1, 2] empty -> 0
    assert bev_semantic_map(vol).tolist() == [[4, 16, 255], [15, 0, 0]]


def test_bev_matches_reference():
    rng = np.random.default_rng(0)
    vol = rng.choice(np.array([0, 0, 0, 0, 255, 3, 7, 11], dtype=np.uint8), size=(9, 7, 5))
    assert (bev_semantic_map(vol) == bev_reference(vol)).all()
    with pytest.raises(ValueError, match=r"\(X, Y, Z\)"):
        bev_semantic_map(np.zeros((4, 4)))


def test_bev_to_image_orientation():
    bev = np.zeros((10, 10), dtype=np.uint8)
    bev[5, 9] = 1   # LiDAR frame: +y = forward
    bev[9, 5] = 2   # +x = right
    img = bev_to_image(bev, "nuscenes")
    assert tuple(np.argwhere(img == 1)[0]) == (0, 5)   # top row
    assert tuple(np.argwhere(img == 2)[0]) == (4, 9)   # right column
    bev = np.zeros((10, 10), dtype=np.uint8)
    bev[9, 5] = 1   # ego / velodyne frame: +x = forward
    bev[5, 9] = 2   # +y = left
    img = bev_to_image(bev, "occ3d")
    assert tuple(np.argwhere(img == 1)[0]) == (0, 4)   # top row
    assert tuple(np.argwhere(img == 2)[0]) == (4, 0)   # left column


def _blocks(shape, front, back, side):
    """Volume with pedestrians in `front`, cars in `back`, barriers in `side` (slices of x, y)."""
    vol = np.zeros(shape, dtype=np.uint8)
    vol[..., 0] = 11
    vol[front + (slice(1, 3),)] = 7
    vol[back + (slice(1, 3),)] = 4
    vol[side + (slice(1, 3),)] = 1
    return vol


def test_bev_png_front_is_up_nuscenes(tmp_path):
    # nuScenes grid (metric axes): +y forward, +x right.
    vol = _blocks((200, 200, 16), front=(slice(90, 110), slice(170, 190)), back=(slice(90, 110), slice(10, 30)),
                  side=(slice(170, 190), slice(90, 110)))
    out = save_bev_comparison(tmp_path / "bev.png", None, vol, dataset="nuscenes")
    rgb = read_png(out)
    _, c = palette("nuscenes")
    ped, car, bar = colour_median(rgb, c[7]), colour_median(rgb, c[4]), colour_median(rgb, c[1])
    assert ped[0] < bar[0] < car[0]          # forward above, back below
    assert bar[1] > ped[1] + 50 and abs(ped[1] - car[1]) < 5  # +x to the right
    no_temp_files(tmp_path)


def test_bev_png_front_is_up_occ3d(tmp_path):
    # Occ3D-like ego frame in voxel units (shape != the Occ3D grid): +x forward, +y left.
    vol = _blocks((20, 20, 4), front=(slice(16, 20), slice(8, 12)), back=(slice(0, 4), slice(8, 12)),
                  side=(slice(8, 12), slice(0, 4)))  # low y = the vehicle's right
    rgb = read_png(save_bev_comparison(tmp_path / "bev.png", vol, vol, dataset="occ3d", title="occ3d"))
    _, c = palette("occ3d")
    ped, car, bar = colour_median(rgb, c[7]), colour_median(rgb, c[4]), colour_median(rgb, c[1])
    assert ped[0] < bar[0] < car[0]
    # Two panels: compare within the left one only (columns left of the figure middle).
    left = rgb[:, : rgb.shape[1] // 2]
    ped_l, bar_l = colour_median(left, c[7]), colour_median(left, c[1])
    assert bar_l[1] > ped_l[1] + 20


def test_bev_comparison_shape_mismatch(tmp_path):
    with pytest.raises(ValueError, match="differ"):
        save_bev_comparison(tmp_path / "x.png", np.zeros((4, 4, 2), np.uint8), np.zeros((4, 5, 2), np.uint8))
    with pytest.raises(ValueError, match="'xyz'"):
        save_bev_comparison(tmp_path / "x.xyz", None, np.zeros((4, 4, 2), np.uint8))
    assert not list(tmp_path.iterdir())


# -------------------------------------------------------------------------------- cameras
CAM_COLOURS = {  # pure colours that no title text or frame uses
    "CAM_FRONT": (250, 10, 10), "CAM_FRONT_RIGHT": (10, 250, 10), "CAM_FRONT_LEFT": (10, 10, 250),
    "CAM_BACK": (250, 250, 10), "CAM_BACK_LEFT": (10, 250, 250), "CAM_BACK_RIGHT": (250, 10, 250),
}


def test_camera_grid_layout(tmp_path):
    images = [np.full((90, 160, 3), CAM_COLOURS[n], dtype=np.uint8) for n in NUSCENES_ORDER]
    images[0][::7] = 0  # some texture so the image is not trivially flat
    rgb = read_png(save_camera_grid(tmp_path / "cams.png", images, NUSCENES_ORDER))
    pos = {n: colour_median(rgb, c) for n, c in CAM_COLOURS.items()}
    for side in ("LEFT", "", "RIGHT"):
        f, b = pos["CAM_FRONT" + ("_" + side if side else "")], pos["CAM_BACK" + ("_" + side if side else "")]
        assert f[0] < b[0] and abs(f[1] - b[1]) < 5  # front row above back row, same column
    for row in ("CAM_FRONT", "CAM_BACK"):
        assert pos[row + "_LEFT"][1] < pos[row][1] < pos[row + "_RIGHT"][1]


def test_camera_grid_bad_names(tmp_path):
    img = np.zeros((9, 16, 3), np.uint8)
    with pytest.raises(ValueError, match="unknown camera"):
        save_camera_grid(tmp_path / "c.png", [img], ["CAM_TOP"])
    with pytest.raises(ValueError, match="twice"):
        save_camera_grid(tmp_path / "c.png", [img, img], ["CAM_FRONT", "FRONT"])
    with pytest.raises(ValueError, match="uint8"):
        save_camera_grid(tmp_path / "c.png", [img.astype(np.float32)], ["CAM_FRONT"])


def _real_cameras(fixtures_dir: Path) -> tuple[list[np.ndarray], list[str]]:
    folder = fixtures_dir / "mmdetection3d" / "demo" / "data" / "nuscenes"
    images = []
    for name in NUSCENES_ORDER:
        (path,) = folder.glob(f"*__{name}__*.jpg")
        with Image.open(path) as im:
            images.append(np.asarray(im.convert("RGB").reduce(8)))  # 1600x900 -> 200x113
    return images, NUSCENES_ORDER


def test_camera_grid_real_images(tmp_path, fixtures_dir):
    images, names = _real_cameras(fixtures_dir)
    rgb = read_png(save_camera_grid(tmp_path / "cams.png", images, names, title="nuScenes scene-0061"))
    assert rgb.shape[1] > rgb.shape[0]


def test_scene_panel(tmp_path, fixtures_dir):
    images, names = _real_cameras(fixtures_dir)
    rng = np.random.default_rng(1)
    gt = np.zeros((200, 200, 16), np.uint8)
    gt[:, :, 2] = 11
    gt[rng.random(gt.shape) < 0.01] = 16
    pred = gt.copy()
    pred[60:70, 90:100, 3:5] = 4
    read_png(save_scene_panel(tmp_path / "scene.png", images, names, gt, pred, "nuscenes", title="demo"))
    read_png(save_scene_panel(tmp_path / "pred.png", images[:3], names[:3], None, pred[::4, ::4], "nuscenes"))
    no_temp_files(tmp_path)


# ------------------------------------------------------------------------------------ depth
def test_depth_comparison(tmp_path):
    rng = np.random.default_rng(2)
    h, w = 90, 160
    image = (np.linspace(0, 255, w)[None, :, None] * np.ones((h, 1, 3))).astype(np.uint8)
    rendered = np.linspace(2, 40, 45 * 80).reshape(45, 80)
    lidar = np.zeros((h, w))
    r, c = rng.integers(0, h, 400), rng.integers(0, w, 400)
    lidar[r, c] = rng.uniform(1, 50, 400)
    read_png(save_depth_comparison(tmp_path / "depth.png", image, rendered, lidar, max_depth=50.0, title="cam"))
    read_png(save_depth_comparison(tmp_path / "depth0.png", image, rendered, np.zeros((h, w)), 50.0))
    with pytest.raises(ValueError, match="image size"):
        save_depth_comparison(tmp_path / "bad.png", image, rendered, np.zeros((h, w + 1)), 50.0)
    with pytest.raises(ValueError, match="max_depth"):
        save_depth_comparison(tmp_path / "bad.png", image, rendered, lidar, 0.0)


# --------------------------------------------------------------------------- sparse queries
def test_sparse_query_counts_reference():
    rng = np.random.default_rng(3)
    shape = (6, 5, 4)
    flat = rng.choice(np.prod(shape), size=40, replace=False)
    idx = np.stack(np.unravel_index(flat, shape), axis=1)
    ref = np.zeros(shape[:2], dtype=np.int64)
    for x, y, _ in idx:
        ref[x, y] += 1
    assert (sparse_query_counts(idx, shape) == ref).all()
    with pytest.raises(ValueError, match="outside"):
        sparse_query_counts(np.array([[6, 0, 0]]), shape)
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        sparse_query_counts(np.zeros((3, 2), np.int64), shape)


def test_sparse_queries_png(tmp_path):
    rng = np.random.default_rng(4)
    levels = []
    for s in ((25, 25, 2), (50, 50, 4), (100, 100, 8)):
        total = int(np.prod(s))
        flat = rng.choice(total, size=total // 5, replace=False)
        levels.append((np.stack(np.unravel_index(flat, s), axis=1), s))
    read_png(save_sparse_queries(tmp_path / "q.png", levels, title="sparse queries"))
    with pytest.raises(ValueError, match="at least one"):
        save_sparse_queries(tmp_path / "q.png", [])


# --------------------------------------------------------------------------- learning curve
def test_learning_curve(tmp_path):
    records = [{"step": s, "loss": 3.0 * np.exp(-s / 40) + 0.1, "loss_depth": 1.0 / (s + 1), "lr": 1e-3}
               for s in range(0, 200, 5)]
    records += [{"step": s, "miou": 0.1 + s / 1000, "iou": 0.2 + s / 800, "split": "val"} for s in (50, 100, 150)]
    read_png(save_learning_curve(tmp_path / "curve.png", records, title="run"))
    with pytest.raises(ValueError, match="'step'"):
        save_learning_curve(tmp_path / "c.png", [{"loss": 1.0}])
    with pytest.raises(ValueError, match="no numeric"):
        save_learning_curve(tmp_path / "c.png", [{"step": 1, "split": "val"}])
    with pytest.raises(ValueError, match="at least one"):
        save_learning_curve(tmp_path / "c.png", [])
