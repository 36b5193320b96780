"""Where a trained model's rendered NeRF depth goes wrong: per LiDAR ray, the depth rendered at one NeRF level
against the LiDAR depth and against the depth at which the ray enters a GT-occupied voxel of that level (the
voxel-entry floor of ``depth_floor.py``), broken down by where the hit lies (the ground layer z = 0, or above
it, near or far).

    python benchmarks/depth_breakdown.py --checkpoint runs/demo/run/checkpoints/step_00001080.pt \\
        --data runs/demo/data --scenes 10
    python benchmarks/depth_breakdown.py ... --set model.nerf.sampler=uniform --set model.nerf.points_per_ray=64

The rays are those ``hybridocc eval`` renders (up to its rays per camera, LiDAR pixels whose hit lies inside
the grid, drawn as a one-process ``hybridocc eval`` draws them); ``--set`` changes the model's config at
evaluation (e.g. the sampler: the same field rendered another way). Writes benchmarks/results/depth_breakdown.json
(``--json PATH`` elsewhere).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import harness

import hybridocc  # noqa: F401  (before torch: the compat shim)
import numpy as np
import torch

from depth_floor import voxel_entry_depth

NEAR = 5.0
"""Hits above the ground layer closer than this (metres of z-depth) are a part of their own."""
FAR_GROUND = 10.0
"""Ground-layer hits are split at this z-depth."""
STEP, BEYOND = 0.04, 2.0
"""Marching step and overshoot of the voxel entry (depth_floor.py's defaults)."""


def breakdown(lidar: np.ndarray, rendered: np.ndarray, entry: np.ndarray, layer: np.ndarray) -> list[dict]:
    """lidar, rendered, entry (R,) z-depths (entry NaN where the ray meets no occupied voxel: left out), layer
    (R,) the z-layer of each hit's voxel -> one row per part: rays, share of the rays, AbsRel of the rendered and
    of the entry depth against LiDAR, the median rendered / LiDAR ratio and the part's share of the summed
    rendered AbsRel."""
    ok = ~np.isnan(entry)
    err = np.abs(rendered - lidar) / lidar
    total = float(err[ok].sum())
    parts = (("all", ok), ("ground layer", layer == 0), ("ground layer, < 10 m", (layer == 0) & (lidar < FAR_GROUND)),
             ("ground layer, >= 10 m", (layer == 0) & (lidar >= FAR_GROUND)), ("above it", layer > 0),
             ("above it, < 5 m", (layer > 0) & (lidar < NEAR)), ("above it, >= 5 m", (layer > 0) & (lidar >= NEAR)))
    rows = []
    for name, mask in parts:
        m = mask & ok
        n = int(m.sum())
        row = {"part": name, "rays": n, "share_of_rays": n / max(int(ok.sum()), 1)}
        if n:
            row.update(abs_rel=float(err[m].mean()), entry_abs_rel=float((np.abs(entry[m] - lidar[m]) / lidar[m]).mean()),
                       median_ratio=float(np.median(rendered[m] / lidar[m])),
                       share_of_error=float(err[m].sum()) / total if total > 0 else 0.0)
        rows.append(row)
    return rows


def measure(checkpoint: Path, data: Path, scenes: int, level: int, overrides: list[str]) -> dict:
    from hybridocc.data.batch import collate
    from hybridocc.data.datasets import build_dataset
    from hybridocc.engine.evaluate import _forward_measured
    from hybridocc.engine.inference import load_model
    from hybridocc.geometry.camera import unproject_pixels

    model, cfg, _ = load_model(checkpoint, overrides)
    model.eval()
    ds = build_dataset(cfg, "val", str(data))
    if scenes > len(ds):
        raise SystemExit(f"--scenes {scenes}: {data} has {len(ds)} val scenes")
    idx = level - 1
    if getattr(model, "branch", None) is None or idx not in model.branch.level_ids:
        raise SystemExit(f"--level {level}: the model has no NeRF branch at V{level}")
    grid = model.grids[idx]
    rows = []
    for i in range(scenes):
        batch = collate([ds[i]])
        with torch.no_grad():
            out = _forward_measured(model, batch, (idx,), seed=i)
        r = out.levels[idx].rendered
        for cam in range(batch.depth.shape[1]):
            keep = r.ray_camera == cam
            if r.depth_inside is not None:
                keep &= r.depth_inside
            pixels, lidar = r.ray_pixel[keep].double(), r.depth_target[keep].double()
            hits = unproject_pixels(pixels, lidar, batch.views.grid2img[0, cam].double())
            origin = torch.linalg.inv(batch.views.grid2cam[0, cam].double())[:3, 3]
            entry = voxel_entry_depth(batch.labels[idx][0], grid, origin, hits, lidar, cfg.model.nerf.near, STEP,
                                      BEYOND)
            layer = grid.point_to_index(hits)[0][:, 2].double()
            rows.append(torch.stack([lidar, r.depth_pred[keep].double(), entry, layer], 1))
    lidar, rendered, entry, layer = torch.cat(rows).numpy().T
    return {"checkpoint": str(checkpoint), "data": str(data), "scenes": scenes, "level": level,
            "overrides": list(overrides), "rays": int(len(lidar)), "parts": breakdown(lidar, rendered, entry, layer)}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, required=True, help="a trained checkpoint with a NeRF branch")
    ap.add_argument("--data", type=Path, required=True, help="its dataset (the val split is measured)")
    ap.add_argument("--scenes", type=int, default=10, help="val scenes to measure (default 10)")
    ap.add_argument("--level", type=int, default=4, help="the NeRF level, 2..4 (default 4 = V4)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="a config override at evaluation (repeatable)")
    ap.add_argument("--json", default=str(harness.result_path("depth_breakdown")), metavar="PATH",
                    help="where the result goes (default benchmarks/results/depth_breakdown.json)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.scenes < 1 or not 2 <= args.level <= 4:
        raise SystemExit("need --scenes >= 1 and --level in 2..4")
    torch.set_num_threads(2)
    result = measure(args.checkpoint, args.data, args.scenes, args.level, args.overrides)
    print(f"V{args.level} rendered depth on {result['rays']} LiDAR rays of {args.scenes} val scenes "
          f"(AbsRel rendered | voxel entry, median rendered / LiDAR, share of the error):")
    for row in result["parts"]:
        if row["rays"]:
            print(f"  {row['part']:22s} {row['rays']:6d} rays ({row['share_of_rays']:.0%}): {row['abs_rel']:.3f} | "
                  f"{row['entry_abs_rel']:.3f}, {row['median_ratio']:.2f}, {row['share_of_error']:.0%}")
    path = harness.write_result(args.json, result)
    print(f"wrote {harness.shown(path)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
