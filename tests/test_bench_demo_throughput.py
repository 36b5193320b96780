"""benchmarks/bench_demo_throughput.py: the samples/s it reads from a run's log and the dataset it refuses."""

from __future__ import annotations

import json

import pytest

from tests.helpers.bench_scripts import load_benchmark


def _log(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_samples_per_second_counts_from_the_given_step_to_the_last(tmp_path):
    mod = load_benchmark("bench_demo_throughput")
    rows = [{"kind": "train", "step": s, "time": 100.0 + 2.0 * s} for s in (1, 5, 10, 15, 20)]
    rows.insert(3, {"kind": "val", "step": 10, "time": 999.0})  # not a train record: ignored
    log = _log(tmp_path / "log.jsonl", rows)
    # steps 10 -> 20 in 20 s, 2 samples per step
    assert mod.samples_per_second(log, 10) == pytest.approx(1.0)
    assert mod.samples_per_second(log, 10, global_batch=4) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="step 12"):
        mod.samples_per_second(log, 12)  # no record at that step
    (tmp_path / "bad.jsonl").write_text('{"kind": "train", "step": 1, "time": 1}\nnot json\n')
    with pytest.raises(ValueError, match="bad.jsonl:2"):
        mod.samples_per_second(tmp_path / "bad.jsonl", 1)


def test_check_dataset_refuses_anything_but_the_demos_dataset(tmp_path):
    from hybridocc.demo import DEFAULTS
    from hybridocc.synth import SYNTH_VERSION

    mod = load_benchmark("bench_demo_throughput")
    with pytest.raises(SystemExit, match="no meta.json"):
        mod.check_dataset(tmp_path)
    meta = {"num_train": DEFAULTS["num_train"], "num_val": DEFAULTS["num_val"], "seed": DEFAULTS["seed"],
            "version": SYNTH_VERSION}
    (tmp_path / "meta.json").write_text(json.dumps(meta))
    assert mod.check_dataset(tmp_path)["num_train"] == DEFAULTS["num_train"]
    (tmp_path / "meta.json").write_text(json.dumps(dict(meta, num_train=4)))
    with pytest.raises(SystemExit, match="meta.json: expected the demo's dataset"):
        mod.check_dataset(tmp_path)
    with pytest.raises(SystemExit, match="--steps > --from-step"):
        mod.main(["--data", str(tmp_path), "--steps", "5", "--from-step", "10"])


def test_warm_page_cache_reads_every_file_once(tmp_path):
    mod = load_benchmark("bench_demo_throughput")
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x.bin").write_bytes(b"\0" * 3000)
    (tmp_path / "y.txt").write_bytes(b"abc")
    assert mod.warm_page_cache(tmp_path, block=1024) == 3003


def test_new_side_names_the_commit_and_the_demo_recipe():
    from hybridocc.config import load_config

    mod = load_benchmark("bench_demo_throughput")
    info = mod.new_side()
    # the demo preset's deltas but its budget (the new side trains --steps): on preset synthetic they give preset demo
    assert not any(o.startswith("train.max_steps=") for o in info["new_demo_overrides"])
    steps = f"train.max_steps={load_config('demo').train.max_steps}"
    assert load_config("synthetic", overrides=[*info["new_demo_overrides"], steps]) == load_config("demo")
    assert "model.backbone.name=resnet10t" in info["new_demo_overrides"]
    if (mod.ROOT / ".git").exists():  # a git checkout, as CI's clone: HEAD's 40 hex digits (+ "-dirty")
        head = info["new_commit"].split("-")[0]
        assert len(head) == 40 and int(head, 16) >= 0
