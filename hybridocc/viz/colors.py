"""Class names and RGB colours of the three label sets, in the labels the model sees (class 0 = empty).

- ``nuscenes`` (aliases ``surroundocc``, ``synthetic``): SurroundOcc-nuScenes, 17 classes, 0 = empty.
- ``occ3d``: our model labels for Occ3D, 18 classes: 0 = free, 1..16 as nuScenes, 17 = others (the
  dataset's own file keeps 0 = others, 17 = free; the data layer maps it, see DESIGN.md §2).
- ``semantickitti`` (alias ``kitti``): the 20 SSC classes of semantic-kitti.yaml's learning map.

Colours follow the palettes most occupancy papers draw with (the SurroundOcc / Occ3D nuScenes palette;
the semantic-kitti.yaml colours converted from BGR to RGB, other-vehicle as MonoScene draws it).
Label 255 (ignore) is not a class: it is drawn in :data:`IGNORE_COLOR`.
"""

from __future__ import annotations

import numpy as np

IGNORE_INDEX = 255
IGNORE_COLOR = (190, 190, 190)
"""Light grey for label 255."""

_NUSCENES = (
    ("empty", (0, 0, 0)),
    ("barrier", (255, 120, 50)),            # orange
    ("bicycle", (255, 192, 203)),           # pink
    ("bus", (255, 255, 0)),                 # yellow
    ("car", (0, 150, 245)),                 # blue
    ("construction_vehicle", (0, 255, 255)),  # cyan
    ("motorcycle", (200, 180, 0)),          # dark yellow
    ("pedestrian", (255, 0, 0)),            # red
    ("traffic_cone", (255, 240, 150)),      # light yellow
    ("trailer", (135, 60, 0)),              # brown
    ("truck", (160, 32, 240)),              # purple
    ("driveable_surface", (255, 0, 255)),   # magenta
    ("other_flat", (175, 0, 75)),           # dark red
    ("sidewalk", (75, 0, 75)),              # dark purple
    ("terrain", (150, 240, 80)),            # light green
    ("manmade", (230, 230, 250)),           # lavender white
    ("vegetation", (0, 175, 0)),            # green
)

_OCC3D = (("free", (0, 0, 0)),) + _NUSCENES[1:] + (("others", (112, 128, 144)),)  # others: slate grey

_SEMANTICKITTI = (
    ("empty", (0, 0, 0)),
    ("car", (100, 150, 245)),
    ("bicycle", (100, 230, 245)),
    ("motorcycle", (30, 60, 150)),
    ("truck", (80, 30, 180)),
    ("other-vehicle", (100, 80, 250)),
    ("person", (255, 30, 30)),
    ("bicyclist", (255, 40, 200)),
    ("motorcyclist", (150, 30, 90)),
    ("road", (255, 0, 255)),
    ("parking", (255, 150, 255)),
    ("sidewalk", (75, 0, 75)),
    ("other-ground", (175, 0, 75)),
    ("building", (255, 200, 0)),
    ("fence", (255, 120, 50)),
    ("vegetation", (0, 175, 0)),
    ("trunk", (135, 60, 0)),
    ("terrain", (150, 240, 80)),
    ("pole", (255, 240, 150)),
    ("traffic-sign", (255, 0, 0)),
)

_TABLES = {"nuscenes": _NUSCENES, "occ3d": _OCC3D, "semantickitti": _SEMANTICKITTI}
_ALIASES = {
    "nuscenes": "nuscenes", "surroundocc": "nuscenes", "synthetic": "nuscenes",
    "occ3d": "occ3d", "semantickitti": "semantickitti", "kitti": "semantickitti",
}
DATASETS = tuple(sorted(_ALIASES))
"""Every dataset name :func:`palette` accepts."""


def canonical_dataset(dataset: str) -> str:
    """'surroundocc' / 'synthetic' -> 'nuscenes', 'kitti' -> 'semantickitti'; unknown names raise."""
    key = str(dataset).lower().replace("-", "").replace("_", "")
    if key not in _ALIASES:
        raise ValueError(f"unknown dataset {dataset!r} for the viz palette; expected one of {DATASETS}")
    return _ALIASES[key]


def palette(dataset: str) -> tuple[tuple[str, ...], np.ndarray]:
    """Class names and colours of a label set.

    Returns (names, colours (C, 3) uint8 RGB); index i is label i. A fresh array each call.
    """
    table = _TABLES[canonical_dataset(dataset)]
    names = tuple(name for name, _ in table)
    colours = np.array([rgb for _, rgb in table], dtype=np.uint8)
    return names, colours


def colorize(labels: np.ndarray, dataset: str) -> np.ndarray:
    """labels (...) integer -> RGB (..., 3) uint8; 255 -> :data:`IGNORE_COLOR`; other unknown labels raise."""
    labels = np.asarray(labels)
    if labels.dtype.kind not in "iu":
        raise ValueError(f"colorize needs integer labels, got dtype {labels.dtype}")
    names, colours = palette(dataset)
    lut = np.zeros((256, 3), dtype=np.uint8)
    lut[: len(names)] = colours
    lut[IGNORE_INDEX] = IGNORE_COLOR
    bad = ((labels < 0) | (labels >= len(names))) & (labels != IGNORE_INDEX)
    if bad.any():
        raise ValueError(
            f"labels hold values {np.unique(labels[bad])[:8].tolist()} outside the {len(names)} classes of "
            f"{canonical_dataset(dataset)!r} (and not the ignore index {IGNORE_INDEX})"
        )
    return lut[labels.astype(np.int64)]
