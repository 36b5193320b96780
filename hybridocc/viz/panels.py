"""PNG panels drawn with matplotlib's Agg canvas (no pyplot, no GUI backend; safe in workers and threads).

Orientation of every bird's-eye view: the ego vehicle's front points up.
- nuScenes / SurroundOcc / synthetic (LiDAR frame, LIDAR_TOP: x right, y forward): image rows run +y up,
  image columns run +x to the right.
- Occ3D (ego frame) and SemanticKITTI (velodyne frame), both x forward, y left: rows run +x up, columns
  run +y to the LEFT (so the right of the image is the vehicle's right).
The 2-D label maps themselves (:func:`bev_semantic_map`) stay indexed [x, y] like the volumes;
:func:`bev_to_image` applies the orientation. Every writer is atomic (temp file + os.replace).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator

from hybridocc.geometry.grid import NUSCENES_GRID, OCC3D_GRID, SEMANTICKITTI_GRID, VoxelGrid
from hybridocc.viz._io import save_figure
from hybridocc.viz.colors import IGNORE_COLOR, IGNORE_INDEX, canonical_dataset, colorize, palette

CAMERA_LAYOUT = {
    "CAM_FRONT_LEFT": (0, 0), "CAM_FRONT": (0, 1), "CAM_FRONT_RIGHT": (0, 2),
    "CAM_BACK_LEFT": (1, 0), "CAM_BACK": (1, 1), "CAM_BACK_RIGHT": (1, 2),
}
"""Surround layout: (row, column) of each nuScenes camera in the 2 x 3 grid."""

_DEFAULT_GRIDS = {"nuscenes": NUSCENES_GRID, "occ3d": OCC3D_GRID, "semantickitti": SEMANTICKITTI_GRID}
_DPI = 100


# ----------------------------------------------------------------------------------------- inputs
def _to_numpy(x, name: str) -> np.ndarray:
    if hasattr(x, "detach"):  # torch.Tensor without importing torch here
        x = x.detach().cpu().numpy()
    if x is None:
        raise ValueError(f"{name} is None")
    return np.asarray(x)


def as_label_volume(x, name: str = "labels") -> np.ndarray:
    """Any (X, Y, Z) integer (or integral float) array / tensor -> uint8 labels (X, Y, Z); 255 = ignore."""
    a = _to_numpy(x, name)
    if a.ndim != 3:
        raise ValueError(f"{name} must be a (X, Y, Z) label volume, got shape {a.shape}")
    if a.dtype == bool:
        return a.astype(np.uint8)
    if a.dtype.kind == "f":
        if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
            raise ValueError(f"{name} is float and holds non-integer labels")
    elif a.dtype.kind not in "iu":
        raise ValueError(f"{name} must hold integer labels, got dtype {a.dtype}")
    if a.size and (a.min() < 0 or a.max() > 255):
        raise ValueError(f"{name} labels must lie in 0..255, got range [{a.min()}, {a.max()}]")
    return a.astype(np.uint8)


def _as_image(x, name: str) -> np.ndarray:
    a = _to_numpy(x, name)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"{name} must be an (H, W, 3) uint8 RGB image, got shape {a.shape} dtype {a.dtype}")
    return a


def _as_depth(x, name: str) -> np.ndarray:
    a = _to_numpy(x, name)
    if a.ndim != 2 or a.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be a 2-D numeric depth map, got shape {a.shape} dtype {a.dtype}")
    return a.astype(np.float64)


# ------------------------------------------------------------------------------------ BEV maths
def bev_semantic_map(labels, empty: int = 0, ignore: int = IGNORE_INDEX) -> np.ndarray:
    """Top-down semantic map: the top-most class of every (x, y) column.

    labels (X, Y, Z) -> (X, Y) uint8 indexed [x, y]. The class of a column is that of its highest voxel
    that is neither ``empty`` nor ``ignore``; a column with no such voxel is ``ignore`` if it holds an
    ignore voxel, else ``empty``. z index grows upward (z up in all three dataset frames).
    """
    vol = as_label_volume(labels)
    valid = (vol != empty) & (vol != ignore)
    z = vol.shape[2]
    top = z - 1 - np.argmax(valid[..., ::-1], axis=-1)
    out = np.take_along_axis(vol, top[..., None], axis=-1)[..., 0]
    fallback = np.where((vol == ignore).any(-1), ignore, empty).astype(np.uint8)
    return np.where(valid.any(-1), out, fallback).astype(np.uint8)


def forward_axis(dataset: str) -> str:
    """'y' for the nuScenes LiDAR frame (x right, y forward), 'x' for Occ3D / SemanticKITTI (x fwd, y left)."""
    return "y" if canonical_dataset(dataset) == "nuscenes" else "x"


def bev_to_image(bev: np.ndarray, dataset: str = "nuscenes") -> np.ndarray:
    """(X, Y, ...) map indexed [x, y] -> (rows, cols, ...) image with the vehicle's front up (module doc)."""
    bev = np.asarray(bev)
    if bev.ndim < 2:
        raise ValueError(f"bev_to_image needs an (X, Y, ...) array, got shape {bev.shape}")
    if forward_axis(dataset) == "y":
        return np.swapaxes(bev, 0, 1)[::-1]  # row r <-> y = Y-1-r, col c <-> x = c
    return bev[::-1, ::-1]  # row r <-> x = X-1-r, col c <-> y = Y-1-c


def _plot_grid(shape: tuple[int, ...], dataset: str, grid: VoxelGrid | None) -> tuple[VoxelGrid, bool]:
    """The grid that gives metric axes, and whether it is metric (else voxel units)."""
    shape = tuple(int(s) for s in shape[:3])
    if grid is not None:
        if tuple(grid.shape) != shape:
            raise ValueError(f"grid shape {grid.shape} does not match the label volume shape {shape}")
        return grid, True
    default = _DEFAULT_GRIDS.get(canonical_dataset(dataset))
    if default is not None and tuple(default.shape) == shape:
        return default, True
    return VoxelGrid((0.0, 0.0, 0.0), tuple(float(s) for s in shape), shape), False


def _extent(grid: VoxelGrid, dataset: str) -> tuple[float, float, float, float]:
    """imshow extent (left, right, bottom, top) of :func:`bev_to_image` output in the frame's metres."""
    (x0, y0, _), (x1, y1, _) = grid.lo, grid.hi
    if forward_axis(dataset) == "y":
        return (x0, x1, y0, y1)
    return (y1, y0, x0, x1)  # horizontal axis is y, decreasing to the right


def _draw_bev(ax, labels2d: np.ndarray, dataset: str, grid: VoxelGrid, metric: bool, title: str) -> None:
    rgb = colorize(labels2d, dataset)
    ax.imshow(bev_to_image(rgb, dataset), origin="upper", extent=_extent(grid, dataset), interpolation="nearest")
    ax.set_title(title, fontsize=11)
    unit = "m" if metric else "voxels"
    if forward_axis(dataset) == "y":
        ax.set_xlabel(f"x ({unit}, right)", fontsize=8)
        ax.set_ylabel(f"y ({unit}, forward)", fontsize=8)
    else:
        ax.set_xlabel(f"y ({unit}, left)", fontsize=8)
        ax.set_ylabel(f"x ({unit}, forward)", fontsize=8)
    ax.tick_params(labelsize=7)
    left, right, bottom, top = _extent(grid, dataset)
    if metric and min(left, right) <= 0 <= max(left, right) and bottom <= 0 <= top:
        ax.plot([0], [0], marker="^", markersize=8, color="white", markeredgecolor="black", linestyle="none")


def _legend_handles(volumes: Sequence[np.ndarray], dataset: str) -> list[Patch]:
    names, colours = palette(dataset)
    present = np.zeros(256, dtype=bool)
    for v in volumes:
        present[np.unique(v)] = True
    handles = [Patch(facecolor=colours[c] / 255.0, edgecolor="black", linewidth=0.4, label=names[c])
               for c in range(1, len(names)) if present[c]]
    if present[IGNORE_INDEX]:
        handles.append(Patch(facecolor=np.array(IGNORE_COLOR) / 255.0, edgecolor="black", linewidth=0.4,
                             label="ignore (255)"))
    return handles


def _add_legend(fig: Figure, handles: list[Patch], ncol: int = 6) -> None:
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncol=min(ncol, len(handles)), fontsize=8,
                   frameon=False)


def _draw_bev_pair(axes, gt, pred, dataset: str, grid: VoxelGrid | None) -> list[np.ndarray]:
    """Draws pred (and GT to its left when given) into ``axes``; returns the volumes drawn."""
    pred_v = as_label_volume(pred, "pred")
    vols = [pred_v]
    titles = ["Prediction"]
    if gt is not None:
        gt_v = as_label_volume(gt, "gt")
        if gt_v.shape != pred_v.shape:
            raise ValueError(f"gt shape {gt_v.shape} and pred shape {pred_v.shape} differ")
        vols, titles = [gt_v, pred_v], ["Ground truth", "Prediction"]
    plot_grid, metric = _plot_grid(pred_v.shape, dataset, grid)
    for ax, vol, t in zip(axes, vols, titles):
        _draw_bev(ax, bev_semantic_map(vol), dataset, plot_grid, metric, t)
    return vols


# -------------------------------------------------------------------------------------- writers
def save_bev_comparison(path: str | os.PathLike, gt, pred, dataset: str = "nuscenes", title: str | None = None,
                        grid: VoxelGrid | None = None) -> Path:
    """GT (X, Y, Z) and prediction (X, Y, Z) label volumes as top-down maps side by side, with a legend.

    ``gt`` may be None (prediction alone). ``grid`` gives metric axes; by default the dataset's grid when
    the shape matches it, else voxel units.
    """
    n = 1 if gt is None else 2
    fig = Figure(figsize=(5.2 * n + 0.4, 6.4), dpi=_DPI, layout="constrained")
    axes = fig.subplots(1, n, squeeze=False)[0]
    vols = _draw_bev_pair(axes, gt, pred, dataset, grid)
    _add_legend(fig, _legend_handles(vols, dataset), ncol=4 * n)
    if title:
        fig.suptitle(title, fontsize=12)
    return save_figure(fig, path)


def _camera_slots(images: Sequence, names: Sequence[str]) -> dict[tuple[int, int], tuple[str, np.ndarray]]:
    if len(images) != len(names):
        raise ValueError(f"got {len(images)} images but {len(names)} camera names")
    slots: dict[tuple[int, int], tuple[str, np.ndarray]] = {}
    for img, name in zip(images, names):
        key = str(name).upper()
        key = key if key.startswith("CAM_") else "CAM_" + key
        if key not in CAMERA_LAYOUT:
            raise ValueError(f"unknown camera name {name!r}; expected nuScenes names {list(CAMERA_LAYOUT)}")
        if CAMERA_LAYOUT[key] in slots:
            raise ValueError(f"camera {key} given twice")
        slots[CAMERA_LAYOUT[key]] = (key, _as_image(img, f"image of {key}"))
    if not slots:
        raise ValueError("no camera images given")
    return slots


def _draw_cameras(fig: Figure, subgrid, slots) -> None:
    for r in range(2):
        for c in range(3):
            ax = fig.add_subplot(subgrid[r, c])
            ax.set_xticks([])
            ax.set_yticks([])
            if (r, c) in slots:
                key, img = slots[(r, c)]
                ax.imshow(img, interpolation="antialiased")
                ax.set_title(key.removeprefix("CAM_"), fontsize=9)
            else:
                ax.set_facecolor("#eeeeee")
                ax.set_title("(missing)", fontsize=9, color="grey")


def _camera_aspect(slots) -> float:
    h, w = next(iter(slots.values()))[1].shape[:2]
    return h / w


def save_camera_grid(path: str | os.PathLike, images: Sequence, names: Sequence[str],
                     title: str | None = None) -> Path:
    """Surround view in 2 x 3: FRONT_LEFT, FRONT, FRONT_RIGHT / BACK_LEFT, BACK, BACK_RIGHT.

    images: (H, W, 3) uint8 each; names: their nuScenes camera names in any order (e.g. the nuScenes order
    CAM_FRONT, CAM_FRONT_RIGHT, CAM_FRONT_LEFT, CAM_BACK, CAM_BACK_LEFT, CAM_BACK_RIGHT). A camera not
    given leaves its slot blank.
    """
    slots = _camera_slots(images, names)
    cell_w = 4.0
    fig = Figure(figsize=(3 * cell_w, 2 * cell_w * _camera_aspect(slots) + 0.9), dpi=_DPI, layout="constrained")
    _draw_cameras(fig, fig.add_gridspec(2, 3), slots)
    if title:
        fig.suptitle(title, fontsize=12)
    return save_figure(fig, path)


def _sample_at(depth: np.ndarray, rows: np.ndarray, cols: np.ndarray, shape_hw: tuple[int, int]) -> np.ndarray:
    """Nearest value of ``depth`` (h, w) at pixels (rows, cols) of an (H, W) image covering the same view."""
    h, w = depth.shape
    big_h, big_w = shape_hw
    r = np.clip(((rows + 0.5) * h / big_h).astype(np.int64), 0, h - 1)
    c = np.clip(((cols + 0.5) * w / big_w).astype(np.int64), 0, w - 1)
    return depth[r, c]


def save_depth_comparison(path: str | os.PathLike, image, rendered, lidar, max_depth: float,
                          title: str | None = None) -> Path:
    """Image (H, W, 3) uint8, rendered depth (h, w) metres, LiDAR depth (H, W) with 0 = no point.

    Four panels: the image, the rendered depth map (stretched over the image), the LiDAR points
    coloured by depth, and the signed error rendered - LiDAR at the LiDAR points (rendered sampled at the
    nearest pixel), titled with AbsRel and RMSE. Depth colours span [0, max_depth].
    """
    img = _as_image(image, "image")
    ren = _as_depth(rendered, "rendered")
    lid = _as_depth(lidar, "lidar")
    if lid.shape != img.shape[:2]:
        raise ValueError(f"lidar depth shape {lid.shape} must equal the image size {img.shape[:2]}")
    if not np.isfinite(max_depth) or max_depth <= 0:
        raise ValueError(f"max_depth must be a positive number, got {max_depth}")
    big_h, big_w = lid.shape
    rows, cols = np.nonzero(lid > 0)
    d_lidar = lid[rows, cols]
    d_ren = _sample_at(ren, rows, cols, (big_h, big_w))
    err = d_ren - d_lidar

    fig = Figure(figsize=(11.0, 11.0 * big_h / big_w + 1.4), dpi=_DPI, layout="constrained")
    (a_img, a_ren), (a_lid, a_err) = fig.subplots(2, 2)
    extent = (-0.5, big_w - 0.5, big_h - 0.5, -0.5)
    dim = (img.astype(np.float32) * 0.45 + 255 * 0.1).astype(np.uint8)
    a_img.imshow(img)
    a_img.set_title("image", fontsize=10)
    im = a_ren.imshow(ren, cmap="turbo", vmin=0, vmax=max_depth, extent=extent, interpolation="nearest")
    a_ren.set_title(f"rendered depth ({ren.shape[1]}x{ren.shape[0]})", fontsize=10)
    fig.colorbar(im, ax=a_ren, shrink=0.85, label="m")
    a_lid.imshow(dim)
    sc = a_lid.scatter(cols, rows, c=d_lidar, cmap="turbo", vmin=0, vmax=max_depth, s=2, linewidths=0)
    a_lid.set_title(f"LiDAR depth ({len(d_lidar)} points)", fontsize=10)
    fig.colorbar(sc, ax=a_lid, shrink=0.85, label="m")
    a_err.imshow(dim)
    if len(err):
        lim = float(max(np.percentile(np.abs(err), 95), 1e-3))
        se = a_err.scatter(cols, rows, c=err, cmap="coolwarm", vmin=-lim, vmax=lim, s=2, linewidths=0)
        fig.colorbar(se, ax=a_err, shrink=0.85, label="rendered - LiDAR (m)")
        abs_rel = float(np.mean(np.abs(err) / d_lidar))
        rmse = float(np.sqrt(np.mean(err**2)))
        a_err.set_title(f"error: AbsRel {abs_rel:.3f}, RMSE {rmse:.2f} m", fontsize=10)
    else:
        a_err.set_title("error: no LiDAR points", fontsize=10)
    for ax in (a_img, a_ren, a_lid, a_err):
        ax.set_xlim(-0.5, big_w - 0.5)
        ax.set_ylim(big_h - 0.5, -0.5)
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=12)
    return save_figure(fig, path)


def sparse_query_counts(indices, shape: Sequence[int]) -> np.ndarray:
    """indices (M, 3) integer [x, y, z] inside ``shape`` (X, Y, Z) -> selected queries per column (X, Y)."""
    idx = _to_numpy(indices, "indices")
    shape = tuple(int(s) for s in shape)
    if len(shape) != 3:
        raise ValueError(f"shape must be (X, Y, Z), got {shape}")
    if idx.ndim != 2 or idx.shape[1] != 3 or (idx.size and idx.dtype.kind not in "iu"):
        raise ValueError(f"indices must be an (M, 3) integer array, got shape {idx.shape} dtype {idx.dtype}")
    idx = idx.astype(np.int64)
    if idx.size and ((idx < 0).any() or (idx >= np.array(shape)).any()):
        raise ValueError(f"indices fall outside the grid shape {shape}")
    flat = idx[:, 0] * shape[1] + idx[:, 1]
    return np.bincount(flat, minlength=shape[0] * shape[1]).reshape(shape[0], shape[1])


def save_sparse_queries(path: str | os.PathLike, levels: Sequence[tuple], dataset: str = "nuscenes",
                        title: str | None = None) -> Path:
    """levels: [(indices (M, 3) int, shape (X, Y, Z)), ...] coarse -> fine, one BEV count map per level.

    Each panel shows how many selected queries each (x, y) column holds (0..Z) and is titled with M and
    M / (X*Y*Z).
    """
    if len(levels) == 0:
        raise ValueError("save_sparse_queries needs at least one level")
    n = len(levels)
    fig = Figure(figsize=(3.6 * n + 0.6, 4.4), dpi=_DPI, layout="constrained")
    axes = fig.subplots(1, n, squeeze=False)[0]
    for i, (ax, level) in enumerate(zip(axes, levels)):
        if len(level) != 2:
            raise ValueError(f"level {i} must be (indices, shape), got {len(level)} items")
        indices, shape = level
        counts = sparse_query_counts(indices, shape)
        total = int(np.prod(shape))
        m = int(counts.sum())
        im = ax.imshow(bev_to_image(counts, dataset), cmap="viridis", vmin=0, vmax=int(shape[2]),
                       interpolation="nearest")
        ax.set_title(f"level {i + 1} {tuple(int(s) for s in shape)}\n{m:,} queries ({100.0 * m / total:.1f}%)",
                     fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        fig.colorbar(im, ax=ax, shrink=0.8, label="queries per column", ticks=MaxNLocator(integer=True))
    if title:
        fig.suptitle(title, fontsize=12)
    return save_figure(fig, path)


_NOT_CURVES = {"step", "epoch", "time", "wall", "wall_time", "elapsed"}


def _curve_groups(records: Sequence[Mapping]) -> dict[str, dict[str, tuple[list, list]]]:
    groups: dict[str, dict[str, tuple[list, list]]] = {"losses": {}, "metrics": {}, "learning rate": {}}
    for i, rec in enumerate(records):
        if not isinstance(rec, Mapping) or "step" not in rec:
            raise ValueError(f"learning-curve record {i} must be a dict with a 'step' key, got {rec!r:.80}")
        for key, val in rec.items():
            if key in _NOT_CURVES or isinstance(val, bool) or not isinstance(val, (int, float, np.number)):
                continue
            if not np.isfinite(val):
                continue
            group = "losses" if "loss" in key else "learning rate" if key == "lr" or key.startswith("lr/") \
                else "metrics"
            xs, ys = groups[group].setdefault(key, ([], []))
            xs.append(float(rec["step"]))
            ys.append(float(val))
    return {g: c for g, c in groups.items() if c}


def save_learning_curve(path: str | os.PathLike, records: Sequence[Mapping], title: str | None = None) -> Path:
    """records: [{'step': int, 'loss': float, 'miou': float, ...}, ...] (e.g. the JSONL log lines).

    Keys containing 'loss' share one panel (log scale when all positive), 'lr' gets its own, every other
    numeric key goes to a metrics panel. Records may hold different keys (train vs eval lines).
    """
    if not records:
        raise ValueError("save_learning_curve needs at least one record")
    groups = _curve_groups(records)
    if not groups:
        raise ValueError("learning-curve records hold no numeric value besides 'step'")
    fig = Figure(figsize=(5.0 * len(groups) + 0.4, 4.0), dpi=_DPI, layout="constrained")
    axes = fig.subplots(1, len(groups), squeeze=False)[0]
    for ax, (group, curves) in zip(axes, groups.items()):
        for key, (xs, ys) in sorted(curves.items()):
            order = np.argsort(xs, kind="stable")
            style = "-" if len(xs) > 1 else "o"
            ax.plot(np.array(xs)[order], np.array(ys)[order], style, label=key, linewidth=1.2, markersize=4)
        if group == "losses" and all(min(ys) > 0 for _, ys in curves.values()):
            ax.set_yscale("log")
        ax.set_title(group, fontsize=10)
        ax.set_xlabel("step", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=12)
    return save_figure(fig, path)


def save_scene_panel(path: str | os.PathLike, images: Sequence, names: Sequence[str], gt, pred,
                     dataset: str = "nuscenes", title: str | None = None, grid: VoxelGrid | None = None) -> Path:
    """The demo's main picture: the 6 cameras (2 x 3 surround layout) on top, GT and prediction BEV below.

    images (H, W, 3) uint8 with their nuScenes camera names; gt / pred (X, Y, Z) labels (gt may be None).
    """
    slots = _camera_slots(images, names)
    n = 1 if gt is None else 2
    width = 13.0
    cam_h = 2 * (width / 3) * _camera_aspect(slots)
    bev_h = width / 2 + 0.4
    fig = Figure(figsize=(width, cam_h + bev_h + 1.4), dpi=_DPI, layout="constrained")
    outer = fig.add_gridspec(2, 1, height_ratios=[cam_h, bev_h])
    _draw_cameras(fig, outer[0].subgridspec(2, 3), slots)
    if n == 2:
        bottom = outer[1].subgridspec(1, 2)
        axes = [fig.add_subplot(bottom[0, 0]), fig.add_subplot(bottom[0, 1])]
    else:
        axes = [fig.add_subplot(outer[1].subgridspec(1, 4)[0, 1:3])]
    vols = _draw_bev_pair(axes, gt, pred, dataset, grid)
    _add_legend(fig, _legend_handles(vols, dataset), ncol=8)
    if title:
        fig.suptitle(title, fontsize=13)
    return save_figure(fig, path)
