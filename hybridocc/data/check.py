"""``hybridocc check-data``: check a dataset before spending hours on it.

:func:`check_dataset` builds the split's dataset from the config (so the infos, calibration and metadata
checks of the readers run) and then, per sample, checks every file the training would read, collecting
one line per problem instead of stopping at the first:

- tokens: non-empty and unique (predict names its files after them; unsafe file names are a warning);
- images: present, decodable (header only when ``quick``), K consistent with the image size
  (principal point inside, fx, fy within 0.1..5 x max(H, W)), one size per sample without ``image_hw``;
- LiDAR: present, size a multiple of the declared layout (``data.lidar_dims`` / the infos'
  ``num_pts_feats``), finite, non-empty, the fraction of points that project into each camera (a
  sweep that lands in no image means wrong extrinsics), a plausibility check of the layout (the
  nuScenes ring column must be integral);
- GT: readable, on the configured grid with labels in range (the readers' checks), the class
  histogram, and the largest occupied index per axis (GT that fills less than half of the grid is
  probably written on a smaller grid).

Errors make ``report.ok`` False (and the CLI exit 1); warnings are printed but do not fail. The trainer
runs ``check_dataset(cfg, root, "train", max_samples=few, quick=True)`` on its first samples.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from hybridocc.data.formats import FormatError, check_intrinsics, read_image_rgb, read_lidar_bin
from hybridocc.limits import short_repr

GRID_FILL_WARN = 0.5
"""Warn when the occupied GT voxels of every checked sample lie below this fraction of the grid in x and y."""


@dataclass
class _CameraView:
    name: str
    image_path: str
    k: np.ndarray
    """(3, 3) intrinsics of the image on disk."""
    lidar2cam: np.ndarray
    """(4, 4) LiDAR-file frame -> camera."""


@dataclass
class _SampleView:
    """What one sample reads, independent of the dataset class."""

    token: str
    where: str
    """Where the sample is described (infos pkl or sequence folder)."""
    cameras: list[_CameraView]
    lidar_path: str
    lidar_dims: int
    gt_path: str
    load_gt: Callable[[], np.ndarray]
    """-> dense labels (X, Y, Z) in model classes (0 empty, 255 ignore); raises on a bad file."""


@dataclass
class CheckReport:
    """Outcome of :func:`check_dataset`. ``ok`` is True when there is no error (warnings allowed)."""

    dataset: str
    split: str
    root: str
    errors: list[str] = field(default_factory=list)
    """One line per problem: file, field, what was expected."""
    warnings: list[str] = field(default_factory=list)
    """Suspicious but usable data (one line each)."""
    num_samples: int = 0
    """Samples in the split."""
    checked: int = 0
    """Samples checked (max_samples)."""
    images: int = 0
    """Images read."""
    image_sizes: list[list[int]] = field(default_factory=list)
    """Distinct (H, W) of the images on disk."""
    lidar_dims: int = 0
    """float32 features per LiDAR point used to read the sweeps."""
    lidar_sweeps: int = 0
    lidar_points: int = 0
    lidar_in_any_camera: int = 0
    """Points that project into at least one camera image (not counted when quick)."""
    lidar_in_camera: dict[str, int] = field(default_factory=dict)
    """Per camera name: points that project into its image."""
    empty_lidar: int = 0
    gt_files: int = 0
    grid_shape: list[int] = field(default_factory=list)
    gt_max_index: list[int] | None = None
    """Largest occupied voxel index per axis over the checked GT (None without GT)."""
    class_names: list[str] = field(default_factory=list)
    class_histogram: list[int] = field(default_factory=list)
    """Voxels per model class over the checked GT."""
    ignore_voxels: int = 0
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.errors

    def to_dict(self) -> dict:
        out = asdict(self)
        out["ok"] = self.ok
        return out

    def format(self) -> str:
        """Problem lines, then a summary table."""
        lines = [f"error: {e}" for e in self.errors] + [f"warning: {w}" for w in self.warnings]
        head = (f"{self.checked} of {self.num_samples} samples checked" if self.num_samples or not self.errors
                else "the split could not be read")
        lines.append(f"check-data: {self.dataset} {self.split} split under {self.root}: {head} ({self.seconds:.1f} s)")
        rows = []
        if self.images:
            sizes = ", ".join(f"{w}x{h}" for h, w in self.image_sizes)
            rows.append(("images", f"{self.images} read, sizes (W x H) {sizes}"))
        if self.lidar_sweeps:
            text = (f"{self.lidar_sweeps} sweeps, {self.lidar_dims} float32 features/point, "
                    f"{self.lidar_points:,} points, {self.empty_lidar} empty")
            if self.lidar_points and self.lidar_in_camera:
                frac = 100.0 * self.lidar_in_any_camera / self.lidar_points
                text += f"; {self.lidar_in_any_camera:,} ({frac:.1f} %) project into >= 1 camera"
            rows.append(("lidar", text))
            if self.lidar_points and self.lidar_in_camera:
                per = ", ".join(f"{n} {100.0 * c / self.lidar_points:.1f} %" for n, c in self.lidar_in_camera.items())
                rows.append(("per camera", per))
        if self.gt_files:
            rows.append(("gt", f"{self.gt_files} files on grid {'x'.join(map(str, self.grid_shape))}, "
                               f"max occupied index {self.gt_max_index}"))
            total = sum(self.class_histogram) + self.ignore_voxels
            if total:
                pairs = zip(self.class_names, self.class_histogram)
                hist = ", ".join(f"{name} {100.0 * c / total:.2f} %" for name, c in pairs if c)
                rows.append(("classes", hist + (f", ignore {100.0 * self.ignore_voxels / total:.2f} %"
                                                  if self.ignore_voxels else "")))
        rows.append(("result", f"{len(self.errors)} error(s), {len(self.warnings)} warning(s): "
                               + ("OK" if self.ok else "FAILED")))
        width = max(len(k) for k, _ in rows)
        lines += [f"  {k:<{width}}  {v}" for k, v in rows]
        return "\n".join(lines)


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    if isinstance(err, KeyError) and len(err.args) == 1 and isinstance(err.args[0], str):
        text = err.args[0]
    return text or type(err).__name__


_EXPECTED = (FileNotFoundError, ValueError, RuntimeError, OSError, KeyError, IndexError, TypeError)


def _class_names(dataset: str, num_classes: int) -> list[str]:
    try:
        from hybridocc.viz.colors import palette

        names = list(palette({"surroundocc": "nuscenes", "synthetic": "nuscenes"}.get(dataset, dataset))[0])
    except (ValueError, KeyError, ImportError):
        names = []
    if len(names) != num_classes:
        names = [f"class{c}" for c in range(num_classes)]
    return names


# ------------------------------------------------------------------------------------ views
def _views(ds, limit: int) -> list[_SampleView]:
    from hybridocc.data.datasets import NuScenesOccDataset, SemanticKittiDataset

    out = []
    if isinstance(ds, NuScenesOccDataset):
        for rec in ds.records[:limit]:
            by_name = {c.name: c for c in rec.cameras}
            cams = [_CameraView(n, by_name[n].image_path, by_name[n].cam_intrinsic, by_name[n].lidar2cam)
                    for n in ds.cameras]
            out.append(_SampleView(
                token=rec.token, where=ds.info_path, cameras=cams, lidar_path=rec.lidar_path,
                lidar_dims=ds.lidar_dims_of(rec), gt_path=ds.gt_path(rec),
                load_gt=lambda rec=rec: ds.load_voxels(rec)[0].numpy(),
            ))
    elif isinstance(ds, SemanticKittiDataset):
        for seq, frame in ds.items[:limit]:
            k, velo2cam = ds.calib[seq]
            folder = ds.root / seq
            out.append(_SampleView(
                token=f"{seq}/{frame}", where=str(folder),
                cameras=[_CameraView("CAM2", str(folder / "image_2" / f"{frame}.png"), k, velo2cam)],
                lidar_path=str(folder / "velodyne" / f"{frame}.bin"), lidar_dims=ds.lidar_dims,
                gt_path=str(folder / "voxels" / f"{frame}.label"),
                load_gt=lambda seq=seq, frame=frame: ds.load_voxels(seq, frame)[0].numpy(),
            ))
    else:
        raise TypeError(f"check_dataset: unsupported dataset class {type(ds).__name__}")
    return out


def _image_hw(path: str, quick: bool, errors: list[str] | None = None) -> tuple[int, int]:
    """(H, W) of the image at ``path``: the header only when ``quick``, else a full decode, which also
    reports (into ``errors``) an image of 64 pixels or more all of one value (all white, all black: a
    bad export)."""
    if not quick:
        rgb = read_image_rgb(path)
        if errors is not None and rgb.shape[0] * rgb.shape[1] >= 64 and int(rgb.min()) == int(rgb.max()):
            errors.append(f"{path}: every pixel of the decoded image has the value {int(rgb.min())} "
                            "(a blank or badly converted image)")
        return tuple(int(v) for v in rgb.shape[:2])
    from PIL import Image, UnidentifiedImageError

    if not os.path.isfile(path):
        raise FileNotFoundError(f"image file not found: {path}")
    try:
        with Image.open(path) as img:
            w, h = img.size
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise FormatError(f"{path}: unreadable image ({type(err).__name__}: {err})") from err
    return int(h), int(w)


def _project_counts(points: np.ndarray, cams: list[_CameraView], sizes: list[tuple[int, int] | None]):
    """-> per camera bool (P,) of points landing inside its image (geometry.project_points' visibility rule)."""
    import torch

    from hybridocc.geometry import project_points

    xyz = torch.from_numpy(points[:, :3].astype(np.float64))[None]  # (1, P, 3)
    masks = []
    for cam, hw in zip(cams, sizes):
        if hw is None:
            masks.append(np.zeros(len(points), dtype=bool))
            continue
        k4 = np.eye(4)
        k4[:3, :3] = cam.k
        lidar2img = torch.from_numpy(k4 @ cam.lidar2cam)[None, None]  # (1, 1, 4, 4)
        _, _, visible = project_points(xyz, lidar2img, hw)  # (1, 1, P)
        masks.append(visible[0, 0].numpy())
    return masks


def _lidar_layout_problem(points: np.ndarray, dims: int) -> str | None:
    """A warning text when the sweep does not look like the declared layout, else None."""
    if dims == 5 and len(points) >= 20:
        ring = points[:, 4]
        fin = np.isfinite(ring)
        integral = fin & (ring == np.round(ring)) & (ring >= 0) & (ring <= 255)
        frac = float(integral.mean())
        if frac < 0.99:
            return (f"only {100 * frac:.0f} % of the 5th column (nuScenes ring index) is an integer in 0..255: "
                    "the file may hold another number of features per point (set data.lidar_dims)")
    return None


# -------------------------------------------------------------------------------- the check
def check_dataset(cfg, data_root: str | os.PathLike | None, split: str = "train", max_samples: int | None = None,
                  quick: bool = False, load_gt: bool = True, dataset=None) -> CheckReport:
    """Check the files of ``split`` (see the module doc) -> CheckReport (never raises on bad data).

    cfg: hybridocc.config.Config; data_root: the ``--data`` folder (None / '' = cfg.data.root);
    max_samples: check only the first N samples (None / 0 = all); quick: the cheap subset for the start of
    training (image headers instead of full decodes, no LiDAR projection statistics); load_gt=False
    skips the ground truth (inference-only data); dataset: an already built dataset of that split.
    """
    start = time.perf_counter()
    d = cfg.data
    root = str(data_root or d.root or "")
    report = CheckReport(dataset=d.dataset, split=split, root=root, grid_shape=[int(v) for v in d.grid.shape],
                         class_names=_class_names(d.dataset, d.num_classes),
                         class_histogram=[0] * int(d.num_classes))
    try:
        if dataset is None:
            from hybridocc.data.datasets import build_dataset

            dataset = build_dataset(cfg, split, root or None, load_gt=load_gt)
        report.num_samples = len(dataset)
        limit = report.num_samples if not max_samples else min(report.num_samples, int(max_samples))
        views = _views(dataset, limit)
    except _EXPECTED as err:
        report.errors.append(_one_line(err))
        report.seconds = time.perf_counter() - start
        return report
    _check_tokens(dataset, report)
    load_lidar = bool(getattr(dataset, "load_lidar", True))
    sizes_seen: set[tuple[int, int]] = set()
    max_index = None
    for view in views:
        report.checked += 1
        sizes = _check_images(view, dataset, report, quick, sizes_seen)
        if load_lidar:
            _check_lidar(view, sizes, report, quick)
        if load_gt and dataset.load_gt:
            idx = _check_gt(view, report)
            if idx is not None:
                max_index = idx if max_index is None else np.maximum(max_index, idx)
    report.image_sizes = [list(s) for s in sorted(sizes_seen)]
    if max_index is not None:
        report.gt_max_index = [int(v) for v in max_index]
        shape = np.asarray(report.grid_shape)
        if report.gt_files and np.all(max_index[:2] + 1 <= GRID_FILL_WARN * shape[:2]):
            report.warnings.append(
                f"{views[0].where}: the occupied GT voxels of the {report.gt_files} checked sample(s) use only indices "
                f"<= {report.gt_max_index} of the configured grid data.grid.shape = {report.grid_shape}: "
                "is the GT written on a smaller grid? (expected data.grid to be the dataset's grid)"
            )
    report.seconds = time.perf_counter() - start
    return report


def _check_tokens(ds, report: CheckReport) -> None:
    records = getattr(ds, "records", None)
    if records is None:
        return
    where = getattr(ds, "info_path", "infos")
    seen: dict[str, int] = {}
    for i, rec in enumerate(records):
        tok = rec.token
        if not tok:
            report.errors.append(f"{where}: sample #{i}: empty token (expected a unique, non-empty sample token)")
            continue
        if tok in seen:
            report.errors.append(f"{where}: sample #{i}: token {short_repr(tok)} repeats sample #{seen[tok]} "
                                 "(expected unique tokens)")
            continue
        seen[tok] = i
        if tok in (".", "..") or "/" in tok or "\\" in tok or "\0" in tok or tok.startswith("."):
            report.warnings.append(f"{where}: sample #{i}: token {short_repr(tok)} is not a safe file name "
                                   "(predict writes <token>.npy)")


def _check_images(view: _SampleView, ds, report: CheckReport, quick: bool,
                  sizes_seen: set) -> list[tuple[int, int] | None]:
    sizes: list[tuple[int, int] | None] = []
    for cam in view.cameras:
        hw = None
        if not cam.image_path:
            report.errors.append(f"{view.where}: sample {view.token}, camera {cam.name}: no image path in the infos")
        else:
            try:
                hw = _image_hw(cam.image_path, quick, report.errors)
                report.images += 1
                sizes_seen.add(hw)
            except _EXPECTED as err:
                report.errors.append(_one_line(err) if cam.image_path in str(err)
                                     else f"{cam.image_path}: sample {view.token}, camera {cam.name}: {_one_line(err)}")
            if hw is not None:
                try:
                    check_intrinsics(cam.k, f"{cam.image_path}: sample {view.token}, camera {cam.name}: "
                                            "the infos' K for this image", hw)
                except FormatError as err:
                    report.errors.append(_one_line(err))
                    hw = None  # no projection statistics with a K that does not fit the image
        sizes.append(hw)
    distinct = {s for s in sizes if s is not None}
    if getattr(ds, "image_hw", None) is None and getattr(ds, "crop", None) is None and len(distinct) > 1:
        report.errors.append(f"{view.where}: sample {view.token}: cameras have different image sizes "
                             f"{sorted(distinct)} (H, W): expected one size, or set data.image_hw")
    return sizes


def _check_lidar(view: _SampleView, sizes, report: CheckReport, quick: bool) -> None:
    report.lidar_dims = view.lidar_dims
    if not view.lidar_path:
        report.errors.append(f"{view.where}: sample {view.token}: no lidar_path in the infos")
        return
    try:
        points = read_lidar_bin(view.lidar_path, view.lidar_dims)
    except _EXPECTED as err:
        report.errors.append(_one_line(err) if view.lidar_path in str(err)
                             else f"{view.lidar_path}: {_one_line(err)}")
        return
    report.lidar_sweeps += 1
    report.lidar_points += len(points)
    if len(points) == 0:
        report.empty_lidar += 1
        report.warnings.append(f"{view.lidar_path}: sample {view.token}: empty LiDAR sweep "
                               "(no depth supervision for this sample)")
        return
    finite = np.isfinite(points[:, :3]).all(axis=1)
    if not finite.all():
        report.warnings.append(f"{view.lidar_path}: {int((~finite).sum())} of {len(points)} points have non-finite "
                               "x, y, z (they are ignored by the depth maps)")
    problem = _lidar_layout_problem(points, view.lidar_dims)
    if problem:
        report.warnings.append(f"{view.lidar_path}: read as {view.lidar_dims} float32 features per point, "
                               f"but {problem}")
    if quick:
        return
    masks = _project_counts(points[finite], view.cameras, sizes)
    for cam, m in zip(view.cameras, masks):
        report.lidar_in_camera[cam.name] = report.lidar_in_camera.get(cam.name, 0) + int(m.sum())
    union = np.logical_or.reduce(masks) if masks else np.zeros(int(finite.sum()), dtype=bool)
    report.lidar_in_any_camera += int(union.sum())
    if finite.any() and not union.any() and any(s is not None for s in sizes):
        report.errors.append(
            f"{view.where}: sample {view.token}: none of the {int(finite.sum())} points of {view.lidar_path} projects "
            "into any camera image (expected some: lidar2cam / K wrong, or the wrong LiDAR file?)"
        )
        return
    for cam, m, hw in zip(view.cameras, masks, sizes):
        if hw is not None and not m.any() and len(view.cameras) > 1:
            report.warnings.append(f"{view.where}: sample {view.token}, camera {cam.name}: no LiDAR point projects "
                                   "into its image (check its lidar2cam)")


def _check_gt(view: _SampleView, report: CheckReport) -> np.ndarray | None:
    try:
        labels = np.asarray(view.load_gt())
    except _EXPECTED as err:
        msg = _one_line(err)
        report.errors.append(msg if (view.gt_path and view.gt_path in msg) or view.where in msg
                             else f"{view.gt_path or view.where}: sample {view.token}: {msg}")
        return None
    report.gt_files += 1
    hist = np.bincount(labels[labels != 255].reshape(-1).astype(np.int64), minlength=len(report.class_histogram))
    for c, n in enumerate(hist[:len(report.class_histogram)]):
        report.class_histogram[c] += int(n)
    report.ignore_voxels += int((labels == 255).sum())
    occ = np.argwhere((labels != 0) & (labels != 255))
    return occ.max(axis=0) if len(occ) else np.zeros(3, dtype=np.int64)
