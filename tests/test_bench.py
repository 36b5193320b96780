"""benchmarks/bench_model.py: the JSON it writes, and the calibration that gives the query counts of a
trained model (explicit: the Occ3D fixture's occupancy pyramid; implicit: the fields' density shift)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import hybridocc  # noqa: F401  (compat shim)
from hybridocc.geometry import VoxelGrid
from hybridocc.model.nerf.fields import TinyField
from hybridocc.model.nerf.render import density_to_occupancy
from tests.helpers.bench_scripts import load_benchmark

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "bench_model.py"
REQUIRED = {"forward_s", "nerf_s", "peak_rss_gib", "params", "queries", "components"}
# a small model: the sparse levels still see the real 200x200x16 grid and its calibrated proposals
SMALL = ["model.backbone.name=resnet18", "model.backbone.dcn_stages=[false,false,false,false]",
         "model.backbone.fpn_channels=32", "model.transformer.num_layers=[1,1,1,1]",
         "model.transformer.embed_dims=[32,32,16,16]", "data.cameras=[CAM_FRONT,CAM_BACK]"]


def _bench():
    return load_benchmark("bench_model")


def _targets_from_fixture(path: Path) -> list[int]:
    """Explicit queries at V2..V4 = 8 x occupied voxels of V1..V3, any-child occupancy (written here
    independently of the harness)."""
    with np.load(path) as npz:
        occ = npz["semantics"] != 17
    out = []
    for f in (8, 4, 2):
        x, y, z = 200 // f, 200 // f, 16 // f
        out.append(8 * int(occ.reshape(x, f, y, f, z, f).any(axis=(1, 3, 5)).sum()))
    return out


@pytest.mark.slow
def test_quick_bench_writes_the_json_with_calibrated_queries(fixtures_dir, tmp_path):
    labels = fixtures_dir / "occ3d_cvpr2023" / "data" / "29796060110c4163b07f06eff4af0753" / "labels.npz"
    targets = _targets_from_fixture(labels)
    assert targets == [5632, 23760, 88784]  # the real Occ3D frame's explicit query counts
    out = tmp_path / "bench.json"
    cmd = [sys.executable, str(SCRIPT), "--quick", "--repeats", "1", "--threads", "1", "--only", "no-nerf",
           "--json", str(out)] + [a for o in SMALL for a in ("--set", o)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
                          timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    payload = json.loads(out.read_text())
    assert payload["precision"] == "fp32"
    assert set(payload["configs"]) == {"no-nerf"}
    assert {"cpu", "isa", "bf16_native", "torch"} <= set(payload["machine"])  # what the timing was taken on
    assert "machine: " in proc.stdout
    r = payload["configs"]["no-nerf"]
    assert REQUIRED <= set(r)
    assert r["forward_s"] > 0 and r["peak_rss_gib"] > 0 and r["params"] > 0 and r["nerf_s"] == 0
    assert "backbone+fpn" in r["components"] and "transformer_V4" in r["components"]
    assert len(r["queries"]) == 4 and r["queries"][0] == 25 * 25 * 2
    for got, want in zip(r["proposals"]["explicit"][1:], targets):
        assert abs(got - want) <= 0.02 * want, (r["proposals"], targets)
    assert r["queries"][1:] == r["proposals"]["explicit"][1:]  # no implicit branch: queries = explicit
    # the uncertain band: free voxels at occupancy 0.3, never explicit; none at V4 (it guides nothing)
    band = r["calibration"]["uncertain"]
    assert len(band) == 4 and band[3] == 0 and all(n > 0 for n in band[:3]), band
    assert r["proposals"]["field_points"] == [0, 0, 0, 0]  # no NeRF branch: no field evaluations
    assert "no-nerf" in proc.stdout


def test_field_calibration_gives_the_target_count_per_level():
    """The warm-up's recorded proposal volume -> density shifts; re-evaluating with them, exactly the
    target number of voxels reach occupancy >= θ at each level."""
    bench = _bench()
    torch.manual_seed(0)
    grids = VoxelGrid((-8.0, -8.0, -2.0), (8.0, 8.0, 2.0), (32, 32, 8)).pyramid(4)
    fields = torch.nn.ModuleList(TinyField(5, 3, 16, 2) for _ in range(3))
    branch = SimpleNamespace(fields=fields, level_ids=(1, 2, 3), shared_field=False, skip_explicit=True)
    targets = {1: 30, 2: 100, 3: 700}
    cal = bench.FieldCalibration(branch, grids, 0.5, targets)
    inputs = {l: (torch.randn(3, grids[l].num_voxels, 5), torch.randn(3, grids[l].num_voxels, 3)) for l in (1, 2, 3)}

    def propose(l):  # max over 3 "cameras" of the voxel occupancy, as NerfBranch.propose fuses them
        s = sum(grids[l].voxel_size) / 3
        with torch.no_grad():
            sigma = fields[l - 1](*inputs[l])  # (3, V)
        return density_to_occupancy(sigma, s).amax(0).reshape(1, *grids[l].shape)

    before = {l: int((propose(l) >= 0.5).sum()) for l in (1, 2, 3)}
    cal.record()
    assert branch.skip_explicit is False  # the warm-up counts over every voxel
    levels = [SimpleNamespace(implicit=None)] + [SimpleNamespace(implicit=propose(l)) for l in (1, 2, 3)]
    shifts = cal.apply(levels)
    assert set(shifts) == {"V2", "V3", "V4"}
    after = {l: int((propose(l) >= 0.5).sum()) for l in (1, 2, 3)}
    assert after == targets, (before, after)
    assert all("forward" not in vars(f) for f in fields)  # the recording forward is gone
    assert branch.skip_explicit is True  # and the config's switch is back


def test_uncertain_band_is_free_voxels_next_to_the_occupied_ones():
    bench = _bench()
    occ = torch.zeros(1, 12, 12, 4, dtype=torch.bool)
    occ[0, 3:6, 3:6, 1:3] = True
    occ[0, 9, 9, 0] = True
    n_occ = int(occ.sum())  # 19
    band = bench.uncertain_band(occ, 0.5, seed=0)
    assert int(band.sum()) == round(0.5 * n_occ)
    assert not (band & occ).any()
    # each band voxel has an occupied voxel in its 26-neighbourhood (checked by shifting, not by pooling)
    idx = band[0].nonzero()
    for x, y, z in idx.tolist():
        nb = occ[0, max(x - 1, 0):x + 2, max(y - 1, 0):y + 2, max(z - 1, 0):z + 2]
        assert nb.any(), (x, y, z)
    assert torch.equal(band, bench.uncertain_band(occ, 0.5, seed=0))  # seeded
    assert not bench.uncertain_band(occ, 0.0).any()
    ring = int((torch.nn.functional.max_pool3d(occ[:, None].float(), 3, 1, 1)[:, 0] > 0).sum()) - n_occ
    assert int(bench.uncertain_band(occ, 100.0).sum()) == ring  # capped by the ring


def test_gt_head_sets_occupied_free_and_uncertain_occupancy():
    bench = _bench()
    torch.manual_seed(0)
    shape = (1, 4, 4, 2)
    occ = torch.zeros(shape, dtype=torch.bool)
    occ[0, 0, 0, 0] = occ[0, 1, 1, 1] = True
    unc = torch.zeros(shape, dtype=torch.bool)
    unc[0, 2, 2, 0] = unc[0, 0, 1, 1] = True
    m = 32
    logits = torch.randn(m, 5) * 3
    level = SimpleNamespace(forward=lambda feats, qs, views, prev=None: ("feat", logits))
    qs = SimpleNamespace(size=m, batch_size=1, gather_dense=lambda dense: dense.reshape(-1))
    bench.gt_head(level, occ, unc)
    feat, out = level.forward(None, qs, None)
    occupancy = 1.0 - out.softmax(dim=1)[:, 0]
    o, u = occ.reshape(-1), unc.reshape(-1)
    assert torch.all(occupancy[o] > 1 - 1e-6) and torch.all(occupancy[~o & ~u] < 1e-6)
    assert torch.allclose(occupancy[u], torch.full((2,), bench.UNCERTAIN_OCCUPANCY), atol=1e-5)
    assert torch.equal(out[:, 1:], logits[:, 1:])  # class logits untouched


def test_ratios_compare_every_config_with_surroundocc():
    bench = _bench()
    cfg = lambda t, rss, n: {"forward_s": t, "nerf_s": n, "peak_rss_gib": rss, "params": 10}  # noqa: E731
    lines = bench.ratios({"precision": "fp32", "configs": {"surroundocc": cfg(2.0, 4.0, 0.0),
                                                            "hybridocc-tiny": cfg(1.0, 2.0, 0.25)}})
    assert len(lines) == 1 and "time 0.50x" in lines[0] and "peak RSS 0.50x" in lines[0] and "NeRF 25 %" in lines[0]
    assert bench.ratios({"precision": "fp32", "configs": {"no-nerf": cfg(1.0, 1.0, 0.0)}}) == []
    # the shared backbone + FPN taken out: (1.0 - 0.5) / (2.0 - 1.5)
    with_backbone = {name: dict(c, components={"backbone+fpn": bb, "other": c["forward_s"] - bb}) for name, c, bb in
                     (("surroundocc", cfg(2.0, 4.0, 0.0), 1.5), ("hybridocc-tiny", cfg(1.0, 2.0, 0.25), 0.5))}
    line, = bench.ratios({"precision": "fp32", "configs": with_backbone})
    assert "time 0.50x (without backbone+fpn 1.00x)" in line


def test_cli_bench_model_forwards_its_arguments_and_json(monkeypatch, tmp_path):
    import runpy

    from hybridocc.cli import main as cli_main

    seen = {}
    monkeypatch.setattr(runpy, "run_path", lambda path, run_name: seen.update(path=path, argv=list(sys.argv),
                                                                            first=sys.path[0]))
    monkeypatch.setattr(sys, "argv", list(sys.argv))
    path_before = list(sys.path)
    out = tmp_path / "b.json"
    assert cli_main(["bench", "--json", str(out), "model", "--precision", "bf16", "--quick"]) == 0
    assert Path(seen["path"]) == SCRIPT
    assert seen["first"] == str(SCRIPT.parent) and sys.path == path_before  # as `python SCRIPT`, then restored
    assert seen["argv"][1:] == ["--precision", "bf16", "--quick", "--json", str(out)]
    assert cli_main(["bench", "model", "--train", "--json", str(out)]) == 0  # after the name: passed through as is
    assert seen["argv"][1:] == ["--train", "--json", str(out)]


def test_rounds_merge_by_the_median_and_steal_is_a_share():
    bench = _bench()
    one = lambda t, c, steal: {"forward_s": t, "nerf_s": t / 4, "peak_rss_gib": 3.0, "cpu_steal": steal,  # noqa: E731
                               "components": {"backbone+fpn": c}, "proposals": {}, "params": 1}
    rounds = [one(10.0, 8.0, 0.1), one(30.0, 20.0, 0.3), one(12.0, 9.0, 0.0)]
    merged = bench.merge_rounds(rounds)
    assert merged["forward_s"] == 12.0 and merged["nerf_s"] == 3.0 and merged["cpu_steal"] == 0.1
    assert merged["components"] == {"backbone+fpn": 9.0} and merged["rounds"] == 3
    assert merged["round_forward_s"] == [10.0, 30.0, 12.0]
    assert bench.merge_rounds(rounds[:1]) is rounds[0]
    assert bench.steal_share((10, 100), (40, 200)) == 0.3 and bench.steal_share((0, 0), (0, 0)) == 0.0
    steal, total = bench.cpu_ticks()
    assert 0 <= steal <= total
