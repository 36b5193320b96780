"""benchmarks/depth_floor.py: the depth at which a ray first enters an occupied voxel, against the entry
computed by hand on a small grid, and the JSON the script writes."""

from __future__ import annotations

import json

import pytest
import torch

import hybridocc  # noqa: F401  (compat shim)
from tests.helpers.bench_scripts import load_benchmark

from hybridocc.geometry import VoxelGrid

GRID = VoxelGrid((0.0, 0.0, 0.0), (8.0, 8.0, 4.0), (8, 8, 4))  # 1 m voxels
HI = torch.tensor(GRID.hi, dtype=torch.float64)


def _labels():
    lab = torch.zeros(8, 8, 4, dtype=torch.long)  # 1 m voxels
    lab[5, 2, 1] = 4  # an occupied voxel spanning x 5..6, y 2..3, z 1..2
    lab[3, 2, 1] = 255  # ignored: never an entry
    return lab


def test_entry_is_where_the_ray_crosses_into_the_first_occupied_voxel():
    floor = load_benchmark("depth_floor")
    origin = torch.tensor([0.5, 2.5, 1.5], dtype=torch.float64)
    # along +x through the ignored voxel into the occupied one: entry at x = 5 (4.5 m from the origin);
    # a hit at x = 5.7 inside the voxel; z-depth = distance along x (the "camera" looks along x)
    hits = torch.tensor([[5.7, 2.5, 1.5],
                         [7.5, 6.5, 1.5],   # along a row with nothing occupied: no entry
                         [5.5, 2.5, 1.5]], dtype=torch.float64)
    depth = hits[:, 0] - origin[0]
    got = floor.voxel_entry_depth(_labels(), GRID, origin, hits, depth, near=0.5, step=0.01, beyond=0.0)
    assert got[0] == pytest.approx(4.5, abs=0.011)
    assert torch.isnan(got[1])
    assert got[2] == pytest.approx(4.5, abs=0.011)
    # a ray starting inside the occupied voxel enters it at its start
    inside = floor.voxel_entry_depth(_labels(), GRID, torch.tensor([5.2, 2.5, 1.5], dtype=torch.float64),
                                     hits[:1], hits[:1, 0] - 5.2, near=0.1, step=0.01, beyond=0.0)
    assert inside[0] == pytest.approx(0.1)


def test_entry_matches_a_loop_over_points_on_a_random_grid():
    floor = load_benchmark("depth_floor")
    g = torch.Generator().manual_seed(0)
    lab = torch.where(torch.rand(8, 8, 4, generator=g) < 0.08, 3, 0)
    origin = torch.tensor([4.0, 4.0, 2.0], dtype=torch.float64)
    hits = torch.rand(40, 3, generator=g, dtype=torch.float64) * HI
    depth = (hits - origin).norm(dim=1)  # "z-depth" = distance: the step is along the ray
    got = floor.voxel_entry_depth(lab, GRID, origin, hits, depth, near=0.05, step=0.05, beyond=0.5, chunk=7)
    for r in range(len(depth)):
        want = float("nan")
        t = 0.05
        while t <= float(depth[r]) + 0.5 + 1e-9:
            p = origin + (hits[r] - origin) * (min(t, float(depth[r]) + 0.5) / depth[r])
            i = [int(v) for v in p.floor()]
            if all(0 <= i[a] < lab.shape[a] for a in range(3)) and 1 <= lab[i[0], i[1], i[2]] <= 254:
                want = min(t, float(depth[r]) + 0.5)
                break
            t += 0.05
        if want != want:
            assert torch.isnan(got[r]), r
        else:
            assert float(got[r]) == pytest.approx(want, abs=1e-6), r


def test_script_writes_each_level_on_generated_scenes(tmp_path):
    floor = load_benchmark("depth_floor")
    out = tmp_path / "floor.json"
    assert floor.main(["--scenes", "1", "--step", "0.2", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert [r["level"] for r in res["levels"]] == [1, 2, 3, 4]
    assert res["rays"] > 1000
    v4 = res["levels"][3]["all"]
    assert 0.0 < v4["abs_rel"] < res["levels"][2]["all"]["abs_rel"]  # finer voxels: entry nearer the hit
    assert v4["count"] + res["levels"][3]["rays_without_entry"] == res["rays"]
