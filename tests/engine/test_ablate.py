"""``hybridocc ablate``: the harness end to end on a tiny budget (2 rows x 2 seeds, 2 steps, 3 scenes), resume
skips finished runs of the same code version and retrains those of another, the rows of the tables (decide
included), per-row seeds, the tables.md sections, and the paired-difference CI against a hand computation."""

from __future__ import annotations

import json
import math

import pytest

from hybridocc import demo
from hybridocc.engine import ablate
from hybridocc.engine.ablate import ROWS, TABLES, mean_std, paired_ci, run_name, t975

TINY = (
    "model.backbone.fpn_channels=16", "model.transformer.embed_dims=[16,16,16,16]",
    "model.transformer.num_layers=[1,1,1,1]", "model.transformer.num_points=[2,2,2,2]", "model.nerf.width=16",
    "model.nerf.rays_per_camera=8", "model.nerf.num_candidates=16", "model.nerf.points_per_ray=8",
    "model.nerf.bce_voxels=64", "train.batch_size=1", "train.warmup_steps=1", "train.check_samples=0",
    "data.num_workers=0", "train.threads=1", "data.image_hw=[48,80]",
)


def test_paired_ci_matches_a_hand_computation():
    # d = row - ref = [0.1, 0.2, 0.05]: mean 0.116667, sd = sqrt((0.016667^2 + 0.083333^2 + 0.066667^2) / 2)
    # = 0.076376, half width = t(0.975, 2) * sd / sqrt(3) = 4.303 * 0.0763763 / 1.7320508 = 0.189744
    d = paired_ci([0.3, 0.5, 0.4], [0.2, 0.3, 0.35])
    assert d["n"] == 3 and d["mean"] == pytest.approx(0.116667, abs=1e-6) and d["std"] == pytest.approx(0.076376, abs=1e-6)
    assert d["ci95"] == pytest.approx([0.116667 - 0.189744, 0.116667 + 0.189744], abs=2e-6)
    # two seeds: t(0.975, 1) = 12.706; d = [0.1, 0.3] -> mean 0.2, sd 0.141421, half = 12.706 * 0.141421 / 1.414214
    two = paired_ci([0.5, 0.6], [0.4, 0.3])
    assert two["ci95"] == pytest.approx([0.2 - 1.2706, 0.2 + 1.2706], abs=1e-6)
    one = paired_ci([0.5], [0.4])
    assert one["mean"] == pytest.approx(0.1) and all(math.isnan(v) for v in one["ci95"])
    assert mean_std([1.0, 2.0, 3.0]) == pytest.approx((2.0, 1.0))
    assert t975(1) == 12.706 and t975(2) == 4.303 and t975(30) == 2.042 and t975(1000) == 1.96
    with pytest.raises(ValueError, match="pair"):
        paired_ci([0.1, 0.2], [0.1])


DECIDE = ("full", "no-nerf", "oracle-proposals", "oracle-degraded", "nerf-no-encoder-grad", "no-train-proposals",
          "no-encoder-grad-no-train-proposals")


def test_rows_and_tables_are_the_papers():
    assert set(ROWS) == {"full", "no-nerf", "no-transformer", "no-sparse-conv", "hierarchical-64",
                         "probabilistic-32", "occupancy-aware-16", "occupancy-aware-32", "occupancy-aware-64",
                         "tiny-field", "surroundocc", *DECIDE}
    assert set(TABLES["iv"]) == {"full", "no-nerf", "no-transformer", "no-sparse-conv"}
    assert run_name("occupancy-aware-32") == "full" and run_name("no-nerf") == "no-nerf"
    # every row's overrides are valid config keys / values on the synthetic preset
    from hybridocc.config import load_config

    for row, ov in ROWS.items():
        cfg = load_config("synthetic", overrides=list(ov))
        assert cfg.model.nerf.points_per_ray == {"occupancy-aware-16": 16, "occupancy-aware-64": 64,
                                                 "hierarchical-64": 64}.get(row, 32) or row == "surroundocc"
    assert load_config("synthetic", overrides=list(ROWS["no-transformer"])).model.nerf.sampler == "probabilistic"


GOLDEN_RECIPE = ("loss.scal=true", "model.backbone.name=resnet10t", "model.backbone.out_indices=[1,2,3]",
                 "model.backbone.stem=plain", "model.nerf.rays_per_camera=64", "model.transformer.num_layers=[2,1,2,2]",
                 "model.transformer.conv_depth=[2,2,2,1]", "model.transformer.column_anchors=[-1.8]",
                 "model.transformer.depth_cue=true",
                 "loss.empty_weight=0.5", "train.lr=2e-3")
"""Golden: the demo's recipe on preset synthetic, written out by hand (what preset demo sets at the model, loss and
optimisation keys)."""
GOLDEN_ROWS = {"full": ("model.nerf.field=resnet", "model.nerf.points_per_ray=32", "model.nerf.num_candidates=128")}
GOLDEN_ROWS["no-nerf"] = (*GOLDEN_ROWS["full"], "model.nerf.enabled=false")


def _golden_overrides(steps: int, seed: int, row: str, extra=()) -> list[str]:
    """Golden: a row's ``--set`` overrides on preset synthetic, budget and cadence first."""
    return [f"train.max_steps={steps}", f"train.seed={seed}", f"train.val_every={steps}",
            f"train.ckpt_every={max(steps // 4, 1)}", "train.log_every=5", *GOLDEN_RECIPE, *GOLDEN_ROWS[row], *extra]


@pytest.mark.parametrize("row, seed, steps, extra", [("full", 0, 1080, ()), ("no-nerf", 2, 1080, ()),
                                                     ("full", 1, 7, ("model.nerf.width=16",))])
def test_row_configs_are_the_golden_ones(row, seed, steps, extra):
    """A row trains the same resolved config as the golden overrides give, every leaf."""
    from hybridocc.config import load_config, to_dict

    settings = ablate.make_settings("iv", "unused", steps=steps, extra=extra)
    got = to_dict(load_config(ablate.PRESET, overrides=ablate.row_overrides(settings, row, seed)))
    want = to_dict(load_config("synthetic", overrides=_golden_overrides(steps, seed, row, extra)))
    assert got == want


def test_recipe_is_the_demo_preset_without_its_budget_and_cadence():
    from hybridocc.config import load_config, to_dict
    from hybridocc.engine.trainer import BOOKKEEPING_KEYS

    synthetic, preset = load_config("synthetic"), load_config("demo")
    with_recipe = load_config(ablate.PRESET, overrides=list(ablate.recipe()))
    assert ablate.PRESET == "synthetic" and ablate.recipe()
    differs = [k for k in BOOKKEEPING_KEYS if _at(preset, k) != _at(synthetic, k)]
    assert differs  # the demo preset sets a budget and a cadence ...
    assert all(_at(with_recipe, k) == _at(synthetic, k) for k in BOOKKEEPING_KEYS)  # ... the recipe does not
    bookkeeping = [f"{'.'.join(k)}={_at(preset, k)}" for k in differs]
    assert to_dict(load_config("synthetic", overrides=[*ablate.recipe(), *bookkeeping])) == to_dict(preset)


def _at(cfg, key):
    for part in key:
        cfg = getattr(cfg, part)
    return cfg


def test_decide_rows_and_the_demo_recipe():
    from hybridocc.config import load_config

    assert TABLES["decide"] == DECIDE and ablate.REFERENCE_ROW["decide"] == "full"
    assert ablate.ALL == ("iv", "v", "vi", "decide")
    assert len({run_name(r) for r in DECIDE}) == len(DECIDE)  # seven distinct runs
    settings = ablate.make_settings("decide", "unused", steps=7, extra=("model.nerf.width=16",))
    recipe = list(ablate.recipe())
    nerf = {}
    for row in DECIDE:
        ov = ablate.row_overrides(settings, row, 1)
        assert ov[:5] == ["train.max_steps=7", "train.seed=1", "train.val_every=7", "train.ckpt_every=1",
                          "train.log_every=5"]
        assert ov[5:] == [*recipe, *ROWS[row], "model.nerf.width=16"]  # recipe, then the row, then the extra
        assert list(ROWS[row][:3]) == list(ablate.FULL)
        cfg = load_config("synthetic", overrides=ov)
        assert cfg.loss.scal and cfg.model.backbone.name == "resnet10t" and cfg.model.nerf.width == 16
        assert cfg.train.batch_size == 2  # the preset's
        nerf[row] = cfg.model.nerf
    assert not nerf["no-nerf"].enabled
    assert nerf["oracle-proposals"].oracle == "gt" and nerf["full"].oracle == "none"
    d = nerf["oracle-degraded"]
    assert d.oracle == "degraded" and d.oracle_precision == ablate.ORACLE_PRECISION
    assert d.oracle_recall == ablate.ORACLE_RECALL
    assert (nerf["nerf-no-encoder-grad"].encoder_grad, nerf["nerf-no-encoder-grad"].train_proposals) == (False, True)
    assert (nerf["no-train-proposals"].encoder_grad, nerf["no-train-proposals"].train_proposals) == (True, False)
    both = nerf["no-encoder-grad-no-train-proposals"]
    assert (both.encoder_grad, both.train_proposals) == (False, False)
    # the demo's regime: its steps and scenes
    assert ablate.DEFAULT_STEPS == ablate.QUICK_STEPS == demo.DEFAULTS["steps"]
    assert ablate.DEFAULT_SEEDS == ablate.QUICK_SEEDS == 3
    assert (ablate.DEFAULT_NUM_TRAIN, ablate.DEFAULT_NUM_VAL) == (demo.DEFAULTS["num_train"], demo.DEFAULTS["num_val"])


def test_per_row_seeds():
    s = ablate.make_settings("all", "unused")
    assert s.seeds_of("full") == s.seeds_of("no-nerf") == 5
    assert s.seeds_of("no-sparse-conv") == s.seeds_of("oracle-proposals") == s.seeds_of("occupancy-aware-32") == 3
    assert ablate.make_settings("quick", "unused").seeds_of("full") == 3  # quick: 3 for all of its rows
    forced = ablate.make_settings("iv", "unused", seeds=2)
    assert forced.seeds_of("full") == forced.seeds_of("no-transformer") == 2  # --seeds: every row
    assert [t for t, _ in s.rows()] == ["iv"] * 4 + ["v"] * 5 + ["vi"] * 3 + ["decide"] * 7


def _plan(logs: list[str]) -> str:
    return next(line for line in logs if " runs (" in line)


def test_end_to_end_tiny_budget_and_resume(tmp_path):
    out = tmp_path / "tables"
    logs: list[str] = []
    payload = ablate.main("iv", out, steps=2, seeds=2, num_train=2, num_val=1, extra=TINY,
                          only=("full", "no-nerf"), log=logs.append)
    assert "(0 finished, 4 to go)" in _plan(logs)
    assert any("ETA" in line for line in logs)
    results = json.loads((out / "results.json").read_text())
    assert [r["iou"] for r in results["runs"]] == [r["iou"] for r in payload["runs"]]
    runs = results["runs"]
    assert [(r["row"], r["seed"]) for r in runs] == [("no-nerf", 0), ("no-nerf", 1), ("full", 0), ("full", 1)]
    for r in runs:
        assert {"table", "row", "seed", "iou", "miou", "per_class_iou", "steps", "wall_s", "commit", "code_version",
                "non_ground", "above_ground", "by_height", "depth", "nerf_proposals"} <= set(r)
        assert r["table"] == "iv" and r["steps"] == 2 and 0.0 <= r["iou"] <= 1.0 and len(r["per_class_iou"]) == 16
        assert r["wall_s"] > 0 and r["commit"] and r["loss_curve"] and r["loss_curve"][-1][0] <= 2
        assert r["code_version"] == ablate.code_version()
        # the synthetic val scenes carry mask_camera: visible / occluded results are present
        assert set(r["visible"]) == {"iou", "miou", "per_class_iou"} and set(r["range"]) == {"0-20", "20-35", "35+"}
        # hybridocc eval's geometry and NeRF results, as it writes them
        assert {"iou"} <= set(r["non_ground"]) and {"iou", "pred", "gt"} <= set(r["above_ground"])
        assert [h["z"] for h in r["by_height"]] == list(range(8))
        if r["row"] == "full":
            assert 4 in {d["level"] for d in r["depth"]} and 4 in {q["level"] for q in r["nerf_proposals"]}
        else:  # no NeRF branch: no rendered depth, no NeRF proposals
            assert r["depth"] is None and r["nerf_proposals"] is None
    saved = json.loads((out / "runs" / "full" / "seed0" / "result.json").read_text())
    assert {"non_ground", "above_ground", "by_height", "depth", "nerf_proposals", "proposals", "code_version",
            "commit"} <= set(saved)
    # seeds are paired and differ: the same seed gives the same data order in both rows, another seed another init
    assert runs[2]["iou"] != runs[3]["iou"] or runs[2]["per_class_iou"] != runs[3]["per_class_iou"]
    s = results["summary"]["iv"]
    ref = [r["iou"] for r in runs if r["row"] == "full"]
    row = [r["iou"] for r in runs if r["row"] == "no-nerf"]
    assert s["no-nerf"]["iou"]["diff"]["mean"] == pytest.approx(sum(row) / 2 - sum(ref) / 2)
    assert s["no-nerf"]["iou"]["diff"]["ci95"] == pytest.approx(paired_ci(row, ref)["ci95"])
    md = (out / "tables.md").read_text()
    assert "Table IV" in md and "33.07" in md and "w.o. NeRF branch" in md
    assert "Predicted vs GT voxels per z-layer" in md and "depth AbsRel V4" in md
    png = (out / "table_iv.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    # train runs on its own folder per (row, seed); a second invocation trains and evaluates nothing
    results_mtime = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/seed*/result.json")}
    assert len(results_mtime) == 4
    logs.clear()
    again = ablate.main("iv", out, steps=2, seeds=2, num_train=2, num_val=1, extra=TINY, only=("full", "no-nerf"),
                        log=logs.append)
    assert "(4 finished, 0 to go)" in _plan(logs) and not any("ETA" in line for line in logs)
    assert {p: p.stat().st_mtime_ns for p in results_mtime} == results_mtime
    assert [r["iou"] for r in again["runs"]] == [r["iou"] for r in runs]
    # a run whose result is missing (killed during its evaluation) continues from its checkpoint: no retraining
    victim = out / "runs" / "full" / "seed1"
    (victim / "result.json").unlink()
    ckpts = sorted((victim / "checkpoints").glob("*.pt"))
    logs.clear()
    ablate.main("iv", out, steps=2, seeds=2, num_train=2, num_val=1, extra=TINY, only=("full", "no-nerf"),
                log=logs.append)
    assert "(3 finished, 1 to go)" in _plan(logs)
    assert sorted((victim / "checkpoints").glob("*.pt")) == ckpts
    assert json.loads((victim / "result.json").read_text())["iou"] == runs[3]["iou"]


def test_code_version_decides_whether_a_run_is_reused(tmp_path, monkeypatch):
    """Same overrides and code version: reused without training. Another code version, or other overrides: the
    folder is moved aside and the run trained from scratch; a started run of other code is never resumed."""
    out = tmp_path / "tables"
    kw = dict(steps=1, seeds=1, num_train=2, num_val=1, extra=TINY, only=("full",))
    logs: list[str] = []
    ablate.main("iv", out, log=logs.append, **kw)
    run = out / "runs" / "full" / "seed0"
    first = json.loads((run / "result.json").read_text())
    version = ablate.code_version()
    assert first["code_version"] == version and first["commit"]
    mtime = (run / "result.json").stat().st_mtime_ns

    def no_training(*args, **kwargs):
        raise AssertionError("a finished run of this code was trained again")

    monkeypatch.setattr(ablate, "_train", no_training)
    logs.clear()
    ablate.main("iv", out, log=logs.append, **kw)
    assert "(1 finished, 0 to go)" in _plan(logs) and (run / "result.json").stat().st_mtime_ns == mtime
    monkeypatch.undo()
    # another code version: retrained from scratch, the old folder kept aside
    monkeypatch.setattr(ablate, "code_version", lambda package=None: "0123456789ab")
    logs.clear()
    ablate.main("iv", out, log=logs.append, **kw)
    assert "(0 finished, 1 to go, 1 of them again from scratch)" in _plan(logs)
    assert any(f"code version {version}, this code is 0123456789ab" in line for line in logs)
    stale = out / "runs" / "full" / f"seed0.stale-{version}"
    assert json.loads((stale / "result.json").read_text()) == first
    assert sorted(p.name for p in (stale / "checkpoints").glob("*.pt"))
    second = json.loads((run / "result.json").read_text())
    assert second["code_version"] == "0123456789ab" and second["steps"] == 1
    assert [json.loads(line)["step"] for line in (run / "log.jsonl").read_text().splitlines()
            if json.loads(line).get("kind") == "train"] == [1]  # a fresh log: nothing resumed
    # a run of other code killed before its result: not resumed, trained again
    (run / "result.json").unlink()
    marker = json.loads((run / ablate.RUN_MARKER).read_text())
    (run / ablate.RUN_MARKER).write_text(json.dumps({**marker, "code_version": "ffffffffffff"}))
    assert ablate.run_state(ablate.make_settings("iv", out, **kw), "full", 0)[0] == "stale"
    logs.clear()
    ablate.main("iv", out, log=logs.append, **kw)
    assert (out / "runs" / "full" / "seed0.stale-ffffffffffff" / "checkpoints").is_dir()
    assert json.loads((run / "result.json").read_text())["code_version"] == "0123456789ab"
    # other overrides: redone as well
    logs.clear()
    ablate.main("iv", out, log=logs.append, **{**kw, "extra": (*TINY, "train.lr=0.002")})
    assert any("other overrides" in line for line in logs)
    assert (out / "runs" / "full" / "seed0.stale-0123456789ab" / "result.json").is_file()


def test_code_version_hashes_the_package_code_only(tmp_path):
    pkg = tmp_path / "hybridocc"
    (pkg / "config").mkdir(parents=True)
    (pkg / "a.py").write_text("x = 1\n")
    (pkg / "config" / "p.yaml").write_text("a: 1\n")
    v = ablate.code_version(pkg)
    assert len(v) == 12 and int(v, 16) >= 0
    (pkg / "notes.md").write_text("docs do not count\n")
    (pkg / "__pycache__").mkdir()
    (pkg / "__pycache__" / "a.cpython-312.pyc").write_bytes(b"\0")
    assert ablate.code_version(pkg) == v
    (pkg / "config" / "p.yaml").write_text("a: 2\n")
    assert ablate.code_version(pkg) != v
    (pkg / "config" / "p.yaml").write_text("a: 1\n")
    (pkg / "b.py").write_text("")
    assert ablate.code_version(pkg) != v
    assert ablate.code_version() == ablate.code_version()  # the installed package: stable


def _fake_result(row: str, seed: int) -> dict:
    """A run's result.json as run_one writes it, with made-up numbers (no training)."""
    nerf = row != "no-nerf"
    base = {"full": 0.60, "no-nerf": 0.61, "oracle-proposals": 0.66}.get(row, 0.59)
    heights = [{"z": z, "iou": 0.1, "pred": 100 + 10 * seed if z == 0 else (0 if row == "no-train-proposals" else 40),
                "gt": 50} for z in range(8)]
    return {"iou": base + 0.002 * seed, "miou": base / 3 + 0.001 * seed, "per_class_iou": [0.1] * 16, "steps": 3,
            "wall_s": 1.0, "commit": "abc", "code_version": "v", "batch_size": 2, "visible": None, "occluded": None,
            "range": None, "loss_curve": [[1, 3.0], [3, 2.0]], "non_ground": {"iou": 0.3},
            "above_ground": {"iou": 0.2, "pred": 280, "gt": 350}, "by_height": heights,
            "depth": [{"level": 3, "abs_rel": 0.3}, {"level": 4, "abs_rel": 0.2}] if nerf else None,
            "nerf_proposals": [{"level": 4, "precision": 0.8, "recall": 0.5, "recall_beyond_explicit": 0.04 + 0.01 * seed}]
            if nerf else None, "proposals": []}


def test_decide_tables_md_has_the_2x2_the_oracle_bound_and_the_z_layers(tmp_path):
    settings = ablate.make_settings("decide", tmp_path)
    pairs = settings.rows()
    results = {(run_name(r), s): _fake_result(r, s) for _, r in pairs for s in range(settings.seeds_of(r))}
    payload = ablate.collect(settings, pairs, results)
    summ = payload["summary"]["decide"]
    assert list(summ) == list(DECIDE) and summ["full"]["n"] == 5 and summ["oracle-proposals"]["n"] == 3
    bound = summ["oracle-proposals"]["iou"]["diff"]
    assert bound["n"] == 3 and bound["mean"] == pytest.approx(0.06)  # paired over the seeds both rows have
    assert summ["no-nerf"]["depth_abs_rel_v4"]["n"] == 0 and summ["full"]["depth_abs_rel_v4"]["mean"] == pytest.approx(0.2)
    assert summ["full"]["nerf_precision_v4"]["mean"] == pytest.approx(0.8)
    assert summ["full"]["nerf_beyond_explicit_v4"]["mean"] == pytest.approx(0.06)  # seeds 0..4
    assert summ["full"]["by_height"][0] == {"z": 0, "pred": pytest.approx(120.0), "gt": pytest.approx(50.0)}
    assert [r["row"] for r in payload["runs"]].count("full") == 5
    assert all({"non_ground", "above_ground", "by_height", "depth", "nerf_proposals"} <= set(r)
               for r in payload["runs"])
    md = ablate.tables_markdown(settings, payload)
    assert "## Decide" in md and "Oracle bound (`oracle-proposals` − `full`, 3 paired seeds): SC IoU +6.00" in md
    assert "Degraded oracle (`oracle-degraded` − `full`" in md
    two_by_two = [line for line in md.splitlines() if line.startswith(("| on |", "| off |"))]
    assert len(two_by_two) == 4  # SC IoU and mIoU, encoder gradient on / off
    assert "`full`" in two_by_two[0] and "`no-train-proposals`" in two_by_two[0]
    assert "`nerf-no-encoder-grad`" in two_by_two[1] and "`no-encoder-grad-no-train-proposals`" in two_by_two[1]
    assert "Predicted vs GT voxels per z-layer" in md
    z_section = md.split("Predicted vs GT voxels per z-layer")[1].split("\n## ")[0]
    z_rows = {line.split(" | ")[0]: line for line in z_section.splitlines() if line.startswith("| `")}
    assert set(z_rows) == {f"| `{r}`" for r in DECIDE}
    assert "| 0 / 50 |" in z_rows["| `no-train-proposals`"]  # the degenerate row: nothing above z0
    assert "| 120 / 50 | 40 / 50 |" in z_rows["| `full`"]
    no_nerf = next(line for line in md.splitlines() if line.startswith("| w.o. NeRF branch (`no-nerf`)"))
    assert no_nerf.rstrip(" |").split(" | ")[7:9] == ["—", "—"]  # no depth, no NeRF proposals without the branch
    assert "`full` 5" in md and "`no-nerf` 5" in md
    png = ablate.plot_table("decide", summ)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    # a subset of the rows (--rows): the 2x2's missing cells and the missing bound stay empty
    some = ablate.make_settings("decide", tmp_path, only=("full", "oracle-degraded"))
    md = ablate.tables_markdown(some, ablate.collect(some, some.rows(), results))
    assert "Degraded oracle" in md and "Oracle bound" not in md
    assert [line.count("| — ") for line in md.splitlines() if line.startswith(("| on |", "| off |"))] == [1, 2, 1, 2]


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="--table: expected one of iv, v, vi, decide, quick, all"):
        ablate.main("vii", tmp_path)
    with pytest.raises(ValueError, match="unknown row"):
        ablate.main("iv", tmp_path, only=("nope",))
    with pytest.raises(ValueError, match="none of them"):
        ablate.main("iv", tmp_path, only=("surroundocc",))
