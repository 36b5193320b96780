"""Self-contained offline HTML viewer of voxel label volumes (hand-written WebGL1, no external requests).

Page data (JSON inside ``<script id="viewer-data">``): title, shape, voxelSize, origin (metric corner of
voxel [0, 0, 0], i.e. VoxelGrid.lo), forward ('x' or 'y': the vehicle's forward axis, for the initial view),
classes / colors (the dataset palette), and per volume: name, n (voxels drawn), occupied (voxels before
culling), classCounts, coordBytes (1 or 2) and data = base64 of the little-endian planar arrays
``x[n], y[n], z[n]`` (uint8 or uint16), ``label[n]`` (uint8), ``faces[n]`` (uint8 bit f set = face f
exposed; faces -x, +x, -y, +y, -z, +z). Only exposed faces are meshed; a voxel whose 6 neighbours are all
drawn has no exposed face and is left out (hidden-voxel culling). Drawn = label neither 0 nor 255.
The page (viewer.js) draws one instance per exposed face (ANGLE_instanced_arrays, 12 bytes a face) and
falls back to a batched triangle buffer without the extension (or with ``#batched`` in the URL); ``#view=N``
opens view N (1-based: the volumes, then "Side by side"). Keys: 1-9 views, e edges, h hide the panel.

``viz_main`` is what ``hybridocc viz`` calls.
"""

from __future__ import annotations

import base64
import html
import json
import os
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path

import numpy as np

from hybridocc.geometry.grid import NUSCENES_GRID, OCC3D_GRID, SEMANTICKITTI_GRID, VoxelGrid
from hybridocc.viz._io import atomic_write_bytes
from hybridocc.viz.colors import IGNORE_INDEX, canonical_dataset, palette
from hybridocc.viz.panels import as_label_volume, forward_axis, save_bev_comparison

_DEFAULT_GRIDS = {"nuscenes": NUSCENES_GRID, "occ3d": OCC3D_GRID, "semantickitti": SEMANTICKITTI_GRID}


# ------------------------------------------------------------------------------------- geometry
def drawn_mask(labels: np.ndarray) -> np.ndarray:
    """labels (X, Y, Z) -> bool (X, Y, Z): voxels the viewer draws (label not 0 and not 255)."""
    return (labels != 0) & (labels != IGNORE_INDEX)


def exposed_faces(labels: np.ndarray) -> np.ndarray:
    """labels (X, Y, Z) -> uint8 (X, Y, Z) face bits: bit f is set when voxel is drawn and its neighbour
    across face f (-x, +x, -y, +y, -z, +z) is not drawn or lies outside the grid. 0 for undrawn voxels."""
    occ = drawn_mask(np.asarray(labels))
    pad = np.pad(occ, 1, constant_values=False)
    core = (slice(1, -1),) * 3
    faces = np.zeros(occ.shape, dtype=np.uint8)
    for axis in range(3):
        for side, step in ((0, -1), (1, 1)):
            sl = list(core)
            sl[axis] = slice(1 + step, pad.shape[axis] - 1 + step)
            faces |= ((~pad[tuple(sl)]) & occ).astype(np.uint8) << (2 * axis + side)
    return faces


def encode_volume(labels: np.ndarray) -> dict:
    """One volume's page record (module doc), with hidden voxels culled."""
    faces = exposed_faces(labels)
    occupied = int(drawn_mask(labels).sum())
    x, y, z = np.nonzero(faces)
    coord_dtype = np.uint8 if max(labels.shape) <= 256 else np.uint16
    if max(labels.shape) > 65536:
        raise ValueError(f"volume shape {labels.shape} is too large for the viewer (at most 65536 per axis)")
    lab = labels[x, y, z]
    parts = [a.astype("<" + np.dtype(coord_dtype).str[1:]) for a in (x, y, z)] + [lab, faces[x, y, z]]
    payload = b"".join(np.ascontiguousarray(p).tobytes() for p in parts)
    classes, counts = np.unique(labels[drawn_mask(labels)], return_counts=True)
    return {
        "n": int(len(x)), "occupied": occupied, "coordBytes": int(np.dtype(coord_dtype).itemsize),
        "classCounts": {str(int(c)): int(k) for c, k in zip(classes, counts)},
        "data": base64.b64encode(payload).decode("ascii"),
    }


def _vector3(v, name: str, positive: bool) -> list[float]:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or (positive and np.any(a <= 0)):
        raise ValueError(f"{name} must be 3 finite{' positive' if positive else ''} numbers, got {v!r}")
    return [float(t) for t in a]


def _template(name: str) -> str:
    return resources.files("hybridocc.viz").joinpath(name).read_text(encoding="utf-8")


def _fill(template: str, values: Sequence[tuple[str, str]]) -> str:
    """Replace each placeholder once, left to right, never inside text already inserted."""
    out, rest = [], template
    for key, value in values:
        head, found, rest = rest.partition(key)
        if not found:
            raise RuntimeError(f"viewer template lacks the placeholder {key}")
        out += [head, value]
    return "".join(out + [rest])


def render_html_viewer(volumes: Mapping[str, np.ndarray], voxel_size, origin, dataset: str = "nuscenes",
                       title: str = "") -> str:
    """The page text of :func:`write_html_viewer`."""
    if not isinstance(volumes, Mapping) or not volumes:
        raise ValueError("volumes must be a non-empty dict {name: (X, Y, Z) labels}")
    names, colours = palette(dataset)
    vols = {str(k): as_label_volume(v, f"volume {k!r}") for k, v in volumes.items()}
    shapes = {v.shape for v in vols.values()}
    if len(shapes) != 1:
        raise ValueError(f"all volumes must share one shape, got {sorted(shapes)}")
    records = []
    for name, vol in vols.items():
        bad = np.unique(vol[(vol >= len(names)) & (vol != IGNORE_INDEX)])
        if bad.size:
            raise ValueError(f"volume {name!r} holds labels {bad[:8].tolist()} but {canonical_dataset(dataset)!r} "
                             f"has {len(names)} classes (255 = ignore)")
        records.append({"name": name, **encode_volume(vol)})
    data = {
        "title": str(title), "shape": list(next(iter(shapes))),
        "voxelSize": _vector3(voxel_size, "voxel_size", True), "origin": _vector3(origin, "origin", False),
        "forward": forward_axis(dataset), "classes": list(names), "colors": colours.tolist(), "volumes": records,
    }
    # '<' escaped so that no text in the JSON can close the <script> element.
    blob = json.dumps(data, separators=(",", ":")).replace("<", "\\u003c")
    return _fill(_template("viewer.html"), [
        ("__TITLE__", html.escape(str(title) or "hybridocc occupancy")),
        ("__VIEWER_DATA__", blob),
        ("__VIEWER_JS__", _template("viewer.js")),
    ])


def write_html_viewer(path: str | os.PathLike, volumes: Mapping[str, np.ndarray], voxel_size, origin,
                      dataset: str = "nuscenes", title: str = "") -> Path:
    """Write ONE self-contained HTML file that renders the label volumes in 3-D, offline.

    volumes: {name: (X, Y, Z) labels} sharing one shape, e.g. {"GT": gt, "Prediction": pred}; the page
    has a button per volume and "Side by side". voxel_size (3,) metres; origin (3,) metric corner of voxel
    [0, 0, 0] (VoxelGrid.lo). Interaction: drag = orbit, wheel = zoom, right/shift-drag = pan.
    """
    text = render_html_viewer(volumes, voxel_size, origin, dataset, title)
    return atomic_write_bytes(path, text.encode("utf-8"))


# ------------------------------------------------------------------------------------- CLI entry
def _npz_semantics_shape(path: Path) -> tuple[int, ...] | None:
    """Shape of the ``semantics`` member of an Occ3D ``.npz`` from its header (None if unreadable)."""
    import zipfile

    import numpy.lib.format as npy_format

    try:
        with zipfile.ZipFile(path) as zf, zf.open("semantics.npy") as fh:
            version = npy_format.read_magic(fh)
            header = npy_format.read_array_header_1_0 if version == (1, 0) else npy_format.read_array_header_2_0
            return tuple(int(s) for s in header(fh)[0])
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None


def _load_labels(path: str | os.PathLike, shape: Sequence[int] | None) -> np.ndarray:
    """Read one label volume -> (X, Y, Z) uint8 labels (0 empty, 255 ignore).

    Accepts a ``.npy`` of SurroundOcc rows (N, 4) [x, y, z, label] (integer or integral float; voxels not
    listed are empty; label 0 in rows is SurroundOcc's "noise" and becomes 255 = ignore, as its loader does),
    which need ``shape``, or of a dense (X, Y, Z) array taken as is (its shape must equal ``shape`` when
    given); an Occ3D ``.npz`` (its ``semantics``, mapped to the model's labels: 17 free -> 0, 0 others -> 17);
    a SemanticKITTI ``.label`` (uint16 raw ids of ``shape``, mapped to the 20 classes).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"label file not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        from hybridocc.data.formats.occ3d import occ3d_to_model

        got = _npz_semantics_shape(path)
        if got is None or len(got) != 3:
            raise ValueError(f"{path}: expected an Occ3D .npz with a 3-D 'semantics' array")
        if shape is not None and got != tuple(int(s) for s in shape):
            raise ValueError(f"{path}: 'semantics' of shape {got}, expected {tuple(shape)}")
        with np.load(path, allow_pickle=False) as npz:
            return occ3d_to_model(npz["semantics"])
    if suffix == ".label":
        from hybridocc.data.formats.semantickitti import SEMANTICKITTI_GRID_SHAPE, read_label_volume

        return read_label_volume(path, None, tuple(int(s) for s in (shape or SEMANTICKITTI_GRID_SHAPE)))
    if suffix != ".npy":
        raise ValueError(f"{path}: expected a .npy file (SurroundOcc rows [x, y, z, label] or a dense volume), "
                         "an Occ3D .npz or a SemanticKITTI .label")
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as e:
        raise ValueError(f"{path}: not a plain numpy array file ({e})") from e
    if arr.ndim == 3:
        if shape is not None and tuple(arr.shape) != tuple(int(s) for s in shape):
            raise ValueError(f"{path}: dense volume of shape {arr.shape}, expected {tuple(shape)}")
        return as_label_volume(arr, str(path))
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"{path}: expected rows (N, 4) [x, y, z, label] or a dense (X, Y, Z) volume, "
                         f"got shape {arr.shape}")
    if shape is None:
        raise ValueError(f"{path}: SurroundOcc rows [x, y, z, label] need the grid shape they were written on: "
                         "pass --grid (small = the synthetic demo grid, nuscenes, occ3d, semantickitti) "
                         "or grid=VoxelGrid(...)")
    if arr.dtype.kind == "f" and (not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr))):
        raise ValueError(f"{path}: rows must hold integers")
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{path}: rows must be numeric, got dtype {arr.dtype}")
    rows = arr.astype(np.int64)
    shape = tuple(int(s) for s in shape)
    idx, lab = rows[:, :3], rows[:, 3]
    if len(rows) and ((idx < 0).any() or (idx >= np.array(shape)).any()):
        raise ValueError(f"{path}: voxel indices up to {idx.max(axis=0).tolist()} fall outside the grid shape {shape}: "
                         "pass --grid for the grid the rows were written on")
    if len(rows) and (lab.min() < 0 or lab.max() > 255):
        raise ValueError(f"{path}: labels must lie in 0..255, got [{lab.min()}, {lab.max()}]")
    vol = np.zeros(shape, dtype=np.uint8)
    vol[idx[:, 0], idx[:, 1], idx[:, 2]] = np.where(lab == 0, IGNORE_INDEX, lab).astype(np.uint8)
    return vol


def _peek_shape(path: str | os.PathLike | None) -> tuple[int, ...] | None:
    """Shape of a plain .npy array from its header (None if unreadable: _load_labels reports the error)."""
    if path is None:
        return None
    if str(path).lower().endswith(".npz"):
        return _npz_semantics_shape(Path(path))
    if str(path).lower().endswith(".label"):
        return None
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
        return tuple(int(s) for s in arr.shape) if isinstance(arr, np.ndarray) else None
    except (OSError, ValueError, TypeError, EOFError):
        return None


def _grid_for_shape(shape: tuple[int, ...], dataset: str) -> VoxelGrid | None:
    """The dataset's grid if it has this shape, else a known grid of this shape (None = voxel units)."""
    from hybridocc.geometry.grid import SYNTHETIC_GRID

    default = None if str(dataset).lower() == "synthetic" else _DEFAULT_GRIDS.get(canonical_dataset(dataset))
    for g in (default, SYNTHETIC_GRID, NUSCENES_GRID, SEMANTICKITTI_GRID):
        if g is not None and tuple(g.shape) == tuple(shape):
            return g
    return None


def viz_main(pred_path: str | os.PathLike, gt_path: str | os.PathLike | None, out_path: str | os.PathLike,
             dataset: str = "nuscenes", grid: VoxelGrid | None = None) -> Path:
    """Prediction (and optional GT) volume -> ``out_path``: a BEV comparison .png or a 3-D viewer .html.
    Volumes: SurroundOcc / dense ``.npy``, Occ3D ``.npz`` (``semantics``), SemanticKITTI ``.label``
    (:func:`_load_labels`).

    The grid: ``grid`` when given (``--grid``); else the shape of a dense (X, Y, Z) volume among the inputs
    (with the metric extent of a known grid of that shape, else voxel units); else, for SurroundOcc rows,
    the dataset's grid (nuscenes / surroundocc, occ3d, semantickitti; the synthetic set has none: pass it),
    refused when the rows fill less than half of it in x and y (a prediction made on a smaller grid would
    be drawn into a corner). Returns the path written.
    """
    out = Path(out_path)
    ext = out.suffix.lower()
    if ext not in (".png", ".html", ".htm"):
        raise ValueError(f"{out}: unknown output extension {ext or '(none)'!r}; use .png (BEV comparison) "
                         f"or .html (3-D viewer)")
    explicit = grid is not None
    dense_shape = None
    if not explicit:
        for path in (pred_path, gt_path):
            peek = _peek_shape(path)
            if peek is not None and len(peek) == 3:
                dense_shape = peek
                break
        if dense_shape is not None:
            grid = _grid_for_shape(dense_shape, dataset)
        else:
            synthetic = str(dataset).lower() == "synthetic"
            grid = None if synthetic else _DEFAULT_GRIDS.get(canonical_dataset(dataset))
    shape = dense_shape if grid is None else grid.shape
    pred = _load_labels(pred_path, shape)
    gt = None if gt_path is None else _load_labels(gt_path, shape)
    if gt is not None and gt.shape != pred.shape:
        raise ValueError(f"{gt_path}: shape {gt.shape} differs from the prediction's {pred.shape}")
    if not explicit and dense_shape is None and grid is not None and Path(pred_path).suffix.lower() == ".npy":
        occ = [np.argwhere(drawn_mask(v)) for v in (pred, gt) if v is not None]
        occ = [o for o in occ if len(o)]
        if occ:
            top = np.max([o.max(axis=0) for o in occ], axis=0)
            if np.all(top[:2] + 1 <= 0.5 * np.asarray(grid.shape[:2])):
                raise ValueError(
                    f"{pred_path}: the rows reach only voxel indices {top.tolist()} of the default "
                    f"{canonical_dataset(dataset)} grid {tuple(grid.shape)}: they were probably written on a smaller "
                    "grid; pass --grid (small = the synthetic demo grid 64x64x8, nuscenes, occ3d, semantickitti)"
                )
    title = Path(pred_path).stem
    if ext == ".png":
        return save_bev_comparison(out, gt, pred, dataset=dataset, title=title, grid=grid)
    volumes = {"Prediction": pred} if gt is None else {"GT": gt, "Prediction": pred}
    voxel_size = (1.0, 1.0, 1.0) if grid is None else grid.voxel_size
    origin = (0.0, 0.0, 0.0) if grid is None else grid.lo
    return write_html_viewer(out, volumes, voxel_size, origin, dataset=dataset, title=title)
