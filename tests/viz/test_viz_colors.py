"""Palettes: class names per anchors.md §1.1 / §2.1 / §5.2, colours per the usual occupancy palettes."""

from __future__ import annotations

import numpy as np
import pytest

from hybridocc.viz.colors import IGNORE_COLOR, colorize, palette

NUSCENES_16 = ["barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
               "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain",
               "manmade", "vegetation"]
KITTI_19 = ["car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist", "motorcyclist",
            "road", "parking", "sidewalk", "other-ground", "building", "fence", "vegetation", "trunk", "terrain",
            "pole", "traffic-sign"]
# semantic-kitti.yaml color_map (BGR!) of the raw id each learning class comes from (other-vehicle drawn
# with the raw 13 'bus' colour, as MonoScene does).
KITTI_BGR = {"car": (245, 150, 100), "bicycle": (245, 230, 100), "motorcycle": (150, 60, 30),
             "truck": (180, 30, 80), "other-vehicle": (250, 80, 100), "person": (30, 30, 255),
             "bicyclist": (200, 40, 255), "motorcyclist": (90, 30, 150), "road": (255, 0, 255),
             "parking": (255, 150, 255), "sidewalk": (75, 0, 75), "other-ground": (75, 0, 175),
             "building": (0, 200, 255), "fence": (50, 120, 255), "vegetation": (0, 175, 0),
             "trunk": (0, 60, 135), "terrain": (80, 240, 150), "pole": (150, 240, 255),
             "traffic-sign": (0, 0, 255)}


def test_class_sets():
    names, colours = palette("nuscenes")
    assert list(names) == ["empty"] + NUSCENES_16 and colours.shape == (17, 3) and colours.dtype == np.uint8
    names, colours = palette("occ3d")
    assert list(names) == ["free"] + NUSCENES_16 + ["others"] and colours.shape == (18, 3)
    names, colours = palette("semantickitti")
    assert list(names) == ["empty"] + KITTI_19 and colours.shape == (20, 3)
    assert palette("surroundocc")[0] == palette("synthetic")[0] == palette("nuscenes")[0]
    assert palette("kitti")[0] == palette("SemanticKITTI")[0]
    with pytest.raises(ValueError, match="unknown dataset"):
        palette("waymo")


@pytest.mark.parametrize("dataset", ["nuscenes", "occ3d", "semantickitti"])
def test_colours_distinct(dataset):
    _, colours = palette(dataset)
    assert len({tuple(c) for c in colours.tolist()}) == len(colours)
    assert tuple(IGNORE_COLOR) not in {tuple(c) for c in colours.tolist()}


def test_nuscenes_hues():
    names, c = palette("nuscenes")
    col = {n: c[i].astype(int) for i, n in enumerate(names)}
    r, g, b = col["car"]
    assert b > r and b > g  # blue
    r, g, b = col["pedestrian"]
    assert r > 200 and g < 60 and b < 60  # red
    r, g, b = col["bus"]
    assert r > 200 and g > 200 and b < 60  # yellow
    r, g, b = col["barrier"]
    assert r > 200 and 60 < g < 180 and b < 100  # orange
    r, g, b = col["construction_vehicle"]
    assert r < 60 and g > 200 and b > 200  # cyan
    r, g, b = col["driveable_surface"]
    assert r > 200 and g < 60 and b > 200  # magenta
    for green in ("terrain", "vegetation"):
        r, g, b = col[green]
        assert g > r and g > b
    _, occ = palette("occ3d")
    assert (occ[1:17] == c[1:17]).all()  # same semantic classes, same colours


def test_semantickitti_is_yaml_bgr_reversed():
    names, c = palette("semantickitti")
    for i, name in enumerate(names[1:], start=1):
        assert tuple(c[i].tolist()) == KITTI_BGR[name][::-1], name


def test_colorize():
    lab = np.array([[0, 4], [255, 16]], dtype=np.uint8)
    rgb = colorize(lab, "nuscenes")
    _, c = palette("nuscenes")
    assert rgb.shape == (2, 2, 3) and rgb.dtype == np.uint8
    assert (rgb[0, 1] == c[4]).all() and (rgb[1, 0] == IGNORE_COLOR).all() and (rgb[1, 1] == c[16]).all()
    with pytest.raises(ValueError, match="outside the 17 classes"):
        colorize(np.array([17]), "nuscenes")
    colorize(np.array([17]), "occ3d")  # 'others' exists there
    with pytest.raises(ValueError, match="integer"):
        colorize(np.array([1.0]), "nuscenes")
