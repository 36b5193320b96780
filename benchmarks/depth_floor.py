"""The depth floor of voxel occupancy: AbsRel / RMSE / δ1 of the depth at which each LiDAR ray first enters a
GT-occupied voxel of each level V1..V4, against the LiDAR depth itself.

A density field trained to fill the occupied voxels of a level (its BCE labels) and rendered along the ray
stops near that entry, not at the surface inside the voxel: on grazing rays (the ground) the entry lies well
in front of the hit. So this is the rendered-depth error of a renderer that is exactly right about voxel
occupancy, the reference for ``hybridocc eval``'s ``"depth"`` rows (the same rays: LiDAR pixels whose hit lies
inside the grid, marched from the branch's ``model.nerf.near``; a ray that meets no occupied voxel before its
hit + ``--beyond`` is left out and counted).

    python benchmarks/depth_floor.py                       # the demo benchmark's first 2 val scenes, generated
    python benchmarks/depth_floor.py --data runs/demo/data --scenes 10

Each ray is marched in steps of ``--step`` metres of camera z-depth (the entry is found to within a step).
Writes benchmarks/results/depth_floor.json (``--json PATH`` elsewhere).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import harness

import hybridocc  # noqa: F401  (before torch: the compat shim)
import torch

from hybridocc.data.batch import collate
from hybridocc.data.datasets import build_dataset
from hybridocc.demo import demo_config
from hybridocc.geometry import VoxelGrid
from hybridocc.geometry.camera import unproject_pixels
from hybridocc.metrics.depth import DepthMetric

NEAR = 5.0
"""Hits closer than this (metres of z-depth) are reported apart as well."""


def voxel_entry_depth(labels: torch.Tensor, grid: VoxelGrid, origin: torch.Tensor,
                      hits: torch.Tensor, depth: torch.Tensor, near: float, step: float, beyond: float,
                      chunk: int = 512) -> torch.Tensor:
    """labels (X, Y, Z) long (1..254 occupied, 255 ignored) on ``grid``, origin (3,) the camera centre, hits (R, 3) the LiDAR hit points, depth (R,) their z-depths -> (R,) float64: the z-depth at
    which the ray first enters an occupied voxel (marched in ``step``s from ``near`` to depth + beyond; ``near``
    itself where the ray starts inside one), NaN where it meets none."""
    if tuple(labels.shape) != tuple(grid.shape):
        raise ValueError(f"voxel_entry_depth: labels {tuple(labels.shape)} do not match the grid {tuple(grid.shape)}")
    out = torch.full_like(depth, float("nan"))
    for k in range(0, len(depth), chunk):
        d, p = depth[k:k + chunk], hits[k:k + chunk]
        t = torch.arange(near, float(d.max()) + beyond + step, step, dtype=torch.float64)
        t = torch.minimum(t[None, :], d[:, None] + beyond)  # (r, S)
        pts = origin + (p - origin)[:, None, :] * (t / d[:, None])[..., None]  # (r, S, 3)
        idx, inside = grid.point_to_index(pts)
        lab = labels[idx[..., 0], idx[..., 1], idx[..., 2]]
        occ = inside & (lab >= 1) & (lab <= 254)
        first = t.gather(1, occ.float().argmax(1, keepdim=True))[:, 0]
        out[k:k + chunk] = torch.where(occ.any(1), first, torch.nan)
    return out


def camera_rays(batch, cam: int, grid: VoxelGrid):
    """The LiDAR pixels of camera ``cam`` (sample 0) whose hit lies inside ``grid`` -> (camera centre (3,),
    hit points (R, 3), z-depths (R,)), float64 in the grid frame; rays through the pixel centres, as the NeRF
    branch casts them."""
    dm = batch.depth[0, cam]
    v, u = torch.nonzero(dm > 0, as_tuple=True)
    d = dm[v, u].double()
    pixels = torch.stack([u.double() + 0.5, v.double() + 0.5], dim=-1)
    pts = unproject_pixels(pixels, d, batch.views.grid2img[0, cam].double())
    keep = grid.point_to_index(pts)[1]
    origin = torch.linalg.inv(batch.views.grid2cam[0, cam].double())[:3, 3]
    return origin, pts[keep], d[keep]


def measure(data: Path, scenes: int, step: float, beyond: float) -> dict:
    cfg = demo_config(data, 1, [])
    ds = build_dataset(cfg, "val", root=str(data))
    if scenes > len(ds):
        raise SystemExit(f"--scenes {scenes}: {data} has {len(ds)} val scenes")
    near = cfg.model.nerf.near  # where the branch's rays start
    grids = VoxelGrid(cfg.data.grid.lo, cfg.data.grid.hi, cfg.data.grid.shape).pyramid(4)  # V1..V4
    metrics = [{part: DepthMetric() for part in ("all", "near", "far")} for _ in range(4)]
    missed, rays = [0] * 4, 0
    for i in range(scenes):
        batch = collate([ds[i]])
        for cam in range(batch.depth.shape[1]):
            origin, hits, depth = camera_rays(batch, cam, grids[-1])
            rays += len(depth)
            for level, labels in enumerate(batch.labels):
                entry = voxel_entry_depth(labels[0], grids[level], origin, hits, depth, near, step, beyond)
                met = ~torch.isnan(entry)
                missed[level] += int((~met).sum())
                for part, keep in (("all", met), ("near", met & (depth < NEAR)), ("far", met & (depth >= NEAR))):
                    metrics[level][part].update(entry[keep], depth[keep])
    rows = []
    for level in range(4):
        row = {"level": level + 1, "rays_without_entry": missed[level]}
        for part, m in metrics[level].items():
            r = m.compute()
            row[part] = {"abs_rel": r["abs_rel"], "rmse": r["rmse"], "delta1": r["a1"], "count": int(r["count"])}
        rows.append(row)
    return {"data": str(data), "scenes": scenes, "rays": rays, "ray_start": near, "step": step, "beyond": beyond, "near": NEAR,
            "grid": {"lo": list(cfg.data.grid.lo), "hi": list(cfg.data.grid.hi), "shape": list(cfg.data.grid.shape)},
            "levels": rows}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=None, help="a synthetic dataset (default: generate the demo "
                                                            "benchmark's first --scenes val scenes)")
    ap.add_argument("--scenes", type=int, default=2, help="val scenes to measure (default 2)")
    ap.add_argument("--step", type=float, default=0.04, help="marching step, metres of z-depth (default 0.04)")
    ap.add_argument("--beyond", type=float, default=2.0, help="march this far past the hit (default 2 m)")
    ap.add_argument("--json", default=str(harness.result_path("depth_floor")), metavar="PATH",
                    help="where the result goes (default benchmarks/results/depth_floor.json)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.scenes < 1 or args.step <= 0 or args.beyond < 0:
        raise SystemExit("need --scenes >= 1, --step > 0 and --beyond >= 0")
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            from hybridocc.geometry import grid_by_name
            from hybridocc.synth import generate_dataset

            data = Path(tmp) / "data"
            generate_dataset(data, 0, args.scenes, 0, grid_by_name("small"), progress=False)
        result = measure(data, args.scenes, args.step, args.beyond)
    print(f"{result['rays']} LiDAR rays with the hit inside the grid, {result['scenes']} val scenes; "
          f"z-depth of the first GT-occupied voxel vs the LiDAR depth (step {args.step:g} m):")
    for row in result["levels"]:
        a, n, f = row["all"], row["near"], row["far"]
        print(f"  V{row['level']}: AbsRel {a['abs_rel']:.3f}  RMSE {a['rmse']:.2f} m  δ1 {a['delta1']:.3f}  "
              f"(hits < {NEAR:g} m: {n['abs_rel']:.3f}, >= {NEAR:g} m: {f['abs_rel']:.3f}; "
              f"{row['rays_without_entry']} rays without an entry)")
    path = harness.write_result(args.json, result)
    print(f"wrote {harness.shown(path)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
