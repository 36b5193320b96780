"""Write the synthetic surround-view occupancy benchmark in the real on-disk formats.

Layout of ``out_dir`` (every path in the info pkls is relative to it, so the folder can be moved):

    samples/CAM_*/<token>__CAM_*.jpg             6 camera images (JPEG, quality 90)
    samples/LIDAR_TOP/<token>__LIDAR_TOP.pcd.bin LiDAR sweep, float32 (N, 5)
    occ/<token>.npy                              SurroundOcc GT rows [x, y, z, label] int64
    occ3d/<token>/labels.npz                     Occ3D-style semantics (17 = free) + masks
    infos_train.pkl, infos_val.pkl               legacy (BEVFormer / SurroundOcc) info pkls
    meta.json                                    seed, grid, image size, version, class frequencies
    README.txt                                   what the folder holds and which frames it uses

Every scene is drawn from its own numpy Generator seeded by (seed, split, index), so the output is
byte-identical for a given seed whatever the number of workers.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import pickle
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hybridocc.data.formats import (
    CameraRecord, SampleRecord, atomic_write, write_legacy_infos, write_lidar_bin, write_occ3d_npz,
    write_surroundocc_npy,
)
from hybridocc.data.formats.occ3d import OCC3D_FREE
from hybridocc.geometry import NAMED_GRIDS, SYNTHETIC_GRID, VoxelGrid, grid_by_name  # noqa: F401 (re-export)
from hybridocc.synth.lidar import LidarSpec, simulate_lidar
from hybridocc.synth.raycast import PinholeRays, SpinningRays
from hybridocc.synth.render import CameraRender, encode_jpeg, render_cameras
from hybridocc.synth.rig import CameraRig, nuscenes_rig
from hybridocc.synth.scene import CLASS_NAMES, NUM_CLASSES, Scene, generate_scene
from hybridocc.synth.voxelize import traverse, voxelize

SYNTH_VERSION = "2"
"""2: hollow buildings (facades), more road / parking / parked cars, urban-heavier styles (driveable_surface is
the largest occupied class, as in SurroundOcc-nuScenes)."""
SMALL_GRID = SYNTHETIC_GRID
"""Default synthetic grid: 51.2 m x 51.2 m x 6.4 m in the LiDAR frame, 0.8 m voxels (64 x 64 x 8)."""
GRIDS = NAMED_GRIDS
"""'small' and 'nuscenes' (the SurroundOcc grid); ``grid_by_name`` (from hybridocc.geometry) picks one."""
SPLITS = ("train", "val")
SCENE_MARGIN = 10.0
"""Objects are placed up to this far (metres) outside the grid, so the images show what lies beyond it."""
DEFAULT_IMAGE_HW = (90, 160)


def scene_token(seed: int, split: str, index: int) -> str:
    """32 hex characters (like nuScenes tokens), a pure function of (seed, split, index)."""
    return hashlib.sha1(f"hybridocc-synth-v{SYNTH_VERSION}:{seed}:{split}:{index}".encode()).hexdigest()[:32]


def scene_rng(seed: int, split: str, index: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), SPLITS.index(split), int(index)])))


# ----------------------------------------------------------------------------------- one scene
@dataclass
class SensorSetup:
    """Everything that is the same for all scenes of a run: grid, rig, rays."""

    grid: VoxelGrid
    image_hw: tuple[int, int]
    rig: CameraRig
    cameras: list[PinholeRays]
    lidar_spec: LidarSpec
    lidar: SpinningRays

    @classmethod
    def create(cls, grid: VoxelGrid, image_hw: tuple[int, int], rig: CameraRig | None = None,
               lidar_spec: LidarSpec | None = None) -> "SensorSetup":
        rig = rig or nuscenes_rig()
        spec = lidar_spec or LidarSpec()
        hw = (int(image_hw[0]), int(image_hw[1]))
        cams = [PinholeRays.from_lidar2img(m, hw) for m in rig.lidar2img(hw)]
        return cls(grid, hw, rig, cams, spec, spec.rays())

    @property
    def extent(self) -> tuple[float, float, float, float]:
        lo, hi = self.grid.lo, self.grid.hi
        return (lo[0] - SCENE_MARGIN, lo[1] - SCENE_MARGIN, hi[0] + SCENE_MARGIN, hi[1] + SCENE_MARGIN)


@dataclass
class SceneData:
    """One generated sample before writing: labels (X, Y, Z) uint8 (0 empty); masks (X, Y, Z) bool;
    renders one per camera; lidar points (N, 5) float32."""

    scene: Scene
    labels: np.ndarray
    renders: list[CameraRender]
    lidar_points: np.ndarray
    mask_lidar: np.ndarray
    mask_camera: np.ndarray


def camera_mask(setup: SensorSetup, labels: np.ndarray, renders: list[CameraRender]) -> np.ndarray:
    """Voxels seen from the cameras: along every pixel ray, up to and including the first occupied GT
    voxel. A ray ends at the latest one voxel size behind the visible surface (the surface may clip an
    empty voxel's corner before the ray reaches the occupied voxel behind it) or at the grid border."""
    occupied = labels != 0
    mask = np.zeros(setup.grid.shape, dtype=bool)
    slack = max(setup.grid.voxel_size)
    for rays, r in zip(setup.cameras, renders):
        t_end = r.depth.reshape(-1) + slack
        mask |= traverse(setup.grid, rays.origin, rays.dirs.reshape(-1, 3), t_end, stop_at=occupied)
    return mask


def make_scene(setup: SensorSetup, seed: int, split: str, index: int) -> SceneData:
    """Draw, voxelise, render and scan one scene (no files written)."""
    rng = scene_rng(seed, split, index)
    scene = generate_scene(rng, setup.extent, setup.rig.ground_z)
    labels = voxelize(scene, setup.grid)
    renders = render_cameras(scene, setup.cameras, rng)
    scan = simulate_lidar(scene, setup.lidar, rng, setup.lidar_spec)
    mask_lidar = traverse(setup.grid, scan.origin, scan.dirs, scan.ranges)
    mask_cam = camera_mask(setup, labels, renders)
    return SceneData(scene, labels, renders, scan.points, mask_lidar, mask_cam)


def sample_paths(out_dir: Path, token: str, camera_names) -> dict[str, Path]:
    paths = {name: out_dir / "samples" / name / f"{token}__{name}.jpg" for name in camera_names}
    paths["LIDAR_TOP"] = out_dir / "samples" / "LIDAR_TOP" / f"{token}__LIDAR_TOP.pcd.bin"
    paths["occ"] = out_dir / "occ" / f"{token}.npy"
    paths["occ3d"] = out_dir / "occ3d" / token / "labels.npz"
    return paths


@dataclass
class SceneResult:
    """What a worker hands back for one written scene."""

    split: str
    index: int
    record: SampleRecord
    class_counts: np.ndarray
    """(NUM_CLASSES,) int64 voxel counts of the GT labels."""
    num_bytes: int
    num_points: int
    style: str


def write_scene(setup: SensorSetup, out_dir: Path, seed: int, split: str, index: int) -> SceneResult:
    """Generate one scene and write all its files (atomically)."""
    data = make_scene(setup, seed, split, index)
    token = scene_token(seed, split, index)
    paths = sample_paths(out_dir, token, setup.rig.names)
    k = setup.rig.intrinsics(setup.image_hw)
    cameras = []
    for c, name in enumerate(setup.rig.names):
        blob = encode_jpeg(data.renders[c].image)
        atomic_write(paths[name], lambda fh, b=blob: fh.write(b))
        cameras.append(CameraRecord(name=name, image_path=str(paths[name]), cam_intrinsic=k[c],
                                    lidar2cam=setup.rig.lidar2cam[c]))
    write_lidar_bin(paths["LIDAR_TOP"], data.lidar_points)
    write_surroundocc_npy(paths["occ"], data.labels)
    sem = np.where(data.labels == 0, OCC3D_FREE, data.labels).astype(np.uint8)
    write_occ3d_npz(paths["occ3d"], sem, data.mask_lidar, data.mask_camera)
    record = SampleRecord(
        token=token, lidar_path=str(paths["LIDAR_TOP"]), occ_path=str(paths["occ"]), cameras=cameras,
        lidar2ego=np.array(setup.rig.lidar2ego), timestamp=1_600_000_000.0 + SPLITS.index(split) * 1e6 + 0.5 * index,
    )
    counts = np.bincount(data.labels.reshape(-1), minlength=NUM_CLASSES).astype(np.int64)
    nbytes = sum(p.stat().st_size for p in paths.values())
    return SceneResult(split, index, record, counts, nbytes, len(data.lidar_points), data.scene.style)


# --------------------------------------------------------------------------------- the dataset
@dataclass(frozen=True)
class DatasetSummary:
    """What ``generate_dataset`` did. class_frequencies: fraction of all GT voxels per class name
    (``empty`` included), over both splits."""

    out_dir: Path
    num_train: int
    num_val: int
    seed: int
    grid: VoxelGrid
    image_hw: tuple[int, int]
    seconds: float
    scenes_per_second: float
    bytes_on_disk: int
    bytes_per_scene: float
    class_frequencies: dict[str, float]
    mean_lidar_points: float
    styles: dict[str, int] = field(default_factory=dict)

    @property
    def num_scenes(self) -> int:
        return self.num_train + self.num_val

    def to_dict(self) -> dict:
        return {
            "out_dir": str(self.out_dir), "num_train": self.num_train, "num_val": self.num_val, "seed": self.seed,
            "grid": self.grid.to_dict(), "image_hw": list(self.image_hw), "seconds": self.seconds,
            "scenes_per_second": self.scenes_per_second, "bytes_on_disk": self.bytes_on_disk,
            "bytes_per_scene": self.bytes_per_scene, "class_frequencies": dict(self.class_frequencies),
            "mean_lidar_points": self.mean_lidar_points, "styles": dict(self.styles),
        }

    def one_line(self) -> str:
        return (f"synth: {self.num_train} train + {self.num_val} val scenes -> {self.out_dir} in {self.seconds:.1f}s "
                f"({self.scenes_per_second:.2f} scenes/s, {self.bytes_on_disk / 1e6:.1f} MB)")


_WORKER: dict = {}


def _worker_init(grid_dict: dict, image_hw: tuple[int, int], out_dir: str, seed: int) -> None:
    grid = VoxelGrid(tuple(grid_dict["lo"]), tuple(grid_dict["hi"]), tuple(grid_dict["shape"]))
    _WORKER.update(setup=SensorSetup.create(grid, image_hw), out_dir=Path(out_dir), seed=seed)


def _worker_task(task: tuple[str, int]) -> SceneResult:
    split, index = task
    return write_scene(_WORKER["setup"], _WORKER["out_dir"], _WORKER["seed"], split, index)


README_TEXT = """hybridocc synthetic surround-view occupancy benchmark (generator version {version})

Procedural driving scenes rendered for the 6-camera rig of one real nuScenes key-frame
(intrinsics scaled to {w}x{h} pixels) and a simulated 32-beam spinning LiDAR. Seed {seed}.

Frames: everything is in the LiDAR (LIDAR_TOP) frame: x right, y forward, z up; the ground is the
plane z = {ground_z:.5f}. lidar2ego in the info pkls is the real rig's.

samples/CAM_*/<token>__CAM_*.jpg             camera images
samples/LIDAR_TOP/<token>__LIDAR_TOP.pcd.bin LiDAR sweep, float32 (N, 5): x, y, z, intensity, ring
occ/<token>.npy                              SurroundOcc-format GT: int64 rows [x, y, z, label] of the
                                             non-empty voxels; label = nuScenes class 1..16 (0 unused)
occ3d/<token>/labels.npz                     Occ3D-format labels: semantics uint8 (17 = free, c = class c),
                                             mask_lidar, mask_camera uint8
infos_train.pkl / infos_val.pkl              legacy BEVFormer/SurroundOcc info pkls; paths relative to
                                             this folder
meta.json                                    generator settings and GT class frequencies

Grid: lo {lo}, hi {hi}, shape {shape} ([x, y, z] index order, voxel centre = lo + (i + 0.5) * size).

NOTE on Occ3D: real Occ3D-nuScenes labels live in the EGO frame on [-40,-40,-1, 40,40,5.4]. For this
synthetic data labels.npz is written on the SAME grid, in the SAME (LiDAR) frame as the SurroundOcc
GT: semantics equals the .npy volume with 0 (empty) -> 17 (free). Load it with the grid above and
an identity ego2lidar, not with the real Occ3D range.
mask_camera: voxels crossed by a camera pixel ray up to and including the first occupied voxel.
mask_lidar: voxels crossed by a LiDAR beam up to and including the voxel of its return.
"""


def _write_text(path: Path, text: str) -> None:
    data = text.encode("utf-8")
    atomic_write(path, lambda fh: fh.write(data))


def generate_dataset(
    out_dir: str | os.PathLike,
    num_train: int,
    num_val: int,
    seed: int,
    grid: VoxelGrid = SMALL_GRID,
    image_hw: tuple[int, int] = DEFAULT_IMAGE_HW,
    workers: int = 1,
    progress: bool = True,
) -> DatasetSummary:
    """Generate ``num_train`` + ``num_val`` scenes into ``out_dir`` (see the module docstring)."""
    if int(num_train) < 0 or int(num_val) < 0 or int(num_train) + int(num_val) < 1:
        raise ValueError(f"need num_train >= 0, num_val >= 0 and at least one scene, got {num_train}, {num_val}")
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if not isinstance(grid, VoxelGrid):
        raise ValueError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
    hw = (int(image_hw[0]), int(image_hw[1]))
    if hw[0] < 8 or hw[1] < 8:
        raise ValueError(f"image_hw must be at least 8 x 8, got {image_hw}")
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    tasks = [("train", i) for i in range(int(num_train))] + [("val", i) for i in range(int(num_val))]
    from tqdm import tqdm

    start = time.perf_counter()
    results: list[SceneResult] = []
    bar = tqdm(total=len(tasks), desc="synth", unit="scene", disable=not progress)
    if workers == 1:
        setup = SensorSetup.create(grid, hw)
        for split, index in tasks:
            results.append(write_scene(setup, out, int(seed), split, index))
            bar.update(1)
    else:
        ctx = multiprocessing.get_context("spawn")
        init_args = (grid.to_dict(), hw, str(out), int(seed))
        with ctx.Pool(int(workers), initializer=_worker_init, initargs=init_args) as pool:
            for res in pool.imap(_worker_task, tasks, chunksize=1):
                results.append(res)
                bar.update(1)
    bar.close()
    rig = nuscenes_rig()
    counts = np.zeros(NUM_CLASSES, dtype=np.int64)
    for res in results:
        counts += res.class_counts
    freqs = {CLASS_NAMES[c]: float(counts[c]) / float(counts.sum()) for c in range(NUM_CLASSES)}
    total_bytes = sum(r.num_bytes for r in results)
    for split in SPLITS:
        # A pickle round trip gives every record the same object-sharing structure whether it was built
        # here or in a worker (pickle memoises shared objects, so sharing changes the pkl's bytes).
        records = [pickle.loads(pickle.dumps(r.record, protocol=4)) for r in results if r.split == split]
        path = out / f"infos_{split}.pkl"
        write_legacy_infos(path, records, metadata={
            "version": f"hybridocc-synth-v{SYNTH_VERSION}", "split": split, "seed": int(seed),
            "grid": grid.to_dict(), "image_hw": list(hw),
        })
        total_bytes += path.stat().st_size
    meta = {
        "generator": "hybridocc.synth", "version": SYNTH_VERSION, "seed": int(seed),
        "num_train": int(num_train), "num_val": int(num_val), "grid": grid.to_dict(), "image_hw": list(hw),
        "frame": "LIDAR_TOP", "ground_z": rig.ground_z, "camera_names": list(rig.names),
        "lidar": {"elevations_deg": list(LidarSpec().elevations_deg), "num_azimuths": LidarSpec().num_azimuths,
                  "max_range": LidarSpec().max_range},
        "class_names": list(CLASS_NAMES), "class_counts": [int(c) for c in counts],
        "class_frequencies": freqs,
        "occ3d": {"path": "occ3d/<token>/labels.npz", "frame": "LIDAR_TOP", "grid": "same as grid",
                  "free_label": OCC3D_FREE},
    }
    _write_text(out / "meta.json", json.dumps(meta, indent=1, sort_keys=True) + "\n")
    lo, hi = grid.lo, grid.hi
    _write_text(out / "README.txt", README_TEXT.format(
        version=SYNTH_VERSION, w=hw[1], h=hw[0], seed=int(seed), ground_z=rig.ground_z,
        lo=list(lo), hi=list(hi), shape=list(grid.shape)))
    total_bytes += (out / "meta.json").stat().st_size + (out / "README.txt").stat().st_size
    seconds = time.perf_counter() - start
    styles: dict[str, int] = {}
    for r in results:
        styles[r.style] = styles.get(r.style, 0) + 1
    return DatasetSummary(
        out_dir=out, num_train=int(num_train), num_val=int(num_val), seed=int(seed), grid=grid, image_hw=hw,
        seconds=seconds, scenes_per_second=len(tasks) / max(seconds, 1e-9), bytes_on_disk=int(total_bytes),
        bytes_per_scene=total_bytes / len(tasks), class_frequencies=freqs,
        mean_lidar_points=float(np.mean([r.num_points for r in results])), styles=styles,
    )
