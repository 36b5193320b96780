"""2-process gloo DDP on CPU (torchrun) against 1-process runs with the same global batch, and sharded eval.

Setup: 6 training samples, 3 steps = 1 epoch, step 1 (0-based) made non-finite on every rank (the skip path
under DDP), backbone BN frozen (norm_eval), dropout 0, NeRF off (its rays are drawn per rank).

- DDP (2 x batch 1) vs 1 process with batch 1 and 2 accumulated micro-batches: the same maths (each sample's
  loss is a mean over its own voxels, the gradients are averaged over the 2 samples; dividing by 2 is exact
  and a 2-term sum is commutative), so the parameters must agree to float round-off: atol 1e-6.
- DDP vs 1 process with batch 2: HybridOccCriterion's CE is a mean over the query voxels of the whole batch,
  so a sample weighs by its number of supervised (sparse-level: selected) voxels instead of 1/2. That is a
  different objective, not an engine error; it is bounded here by a relative update difference
  ||Δ_ddp - Δ_b2|| / ||Δ_b2|| < 0.05 (Δ = final - initial parameters; measured ~1e-2 or less) and reported.
- Sharded evaluation (no padding, confusion counts all-reduced) equals the 1-process evaluation of the same
  weights exactly, and the ranks saw every val sample exactly once.

The trainings of the three tests run as jobs of one torchrun (tests/engine/ddp_worker.py), in turn: the
ranks' start-up, most of a 2-rank run's time here, is paid once.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
import torch

from tests.engine.ddp_worker import JOB_MARKER
from tests.helpers.engine_cli import REPO, cli_env
from tests.helpers.engine_data import engine_config

from hybridocc.data.datasets import build_dataset
from hybridocc.engine.checkpoint import load_checkpoint
from hybridocc.engine.evaluate import evaluate_model
from hybridocc.engine.inference import load_model
from hybridocc.engine.trainer import TrainOptions, train
from hybridocc.model.build import build_model

DDP_EXTRA = ("train.max_steps=3", "train.ckpt_every=0", "eval.max_samples=0")
INJECT = {1}
TORCH_UNUSED_WARNING = "find_unused_parameters=True was specified in DDP constructor"
JOBS = {  # name: ddp_worker's job options and overrides, run in this order by one torchrun
    "ddp": ("--inject", ",".join(map(str, sorted(INJECT))), *DDP_EXTRA),
    "empty": ("--no-eval", "--empty-rank", "1", "model.nerf.enabled=true", "train.max_steps=3", "train.ckpt_every=0"),
    "ablation": ("--no-eval", "model.nerf.enabled=true", "model.transformer.enabled=false", "train.max_steps=2",
                 "train.ckpt_every=0"),
}


def _float_state(sd: dict) -> dict:
    return {k: v.double() for k, v in sd.items() if v.is_floating_point()}


def _by_job(text: str) -> dict[str, str]:
    """Output split at ddp_worker's job lines: {job name: what followed its line}."""
    parts, name = {}, None
    for line in text.splitlines(keepends=True):
        if line.startswith(JOB_MARKER):
            name = line[len(JOB_MARKER):].strip()
            parts[name] = ""
        elif name is not None:
            parts[name] += line
    return parts


@pytest.fixture(scope="module")
def ddp_runs(engine_data, tmp_path_factory):
    """The three trainings of this file as jobs of ONE torchrun of 2 gloo ranks of ddp_worker (one start-up of
    the ranks for all), while the 1-process references of the first one train in this process."""
    tmp = tmp_path_factory.mktemp("ddp")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "tests.engine.ddp_worker", str(engine_data)]
    for i, (name, args) in enumerate(JOBS.items()):
        cmd += [*(["--then"] if i else []), str(tmp / name), str(tmp / f"{name}.json"), *args]
    with open(tmp / "stdout.txt", "w") as out, open(tmp / "stderr.txt", "w") as err:  # files: no pipe to fill
        proc = subprocess.Popen(cmd, cwd=REPO, env=cli_env(), stdout=out, stderr=err, text=True)
    try:
        refs = {}
        for name, extra in (("acc2", "train.accumulate=2"), ("b2", "train.batch_size=2")):
            res = train(engine_config(*DDP_EXTRA, extra), tmp / name, str(engine_data),
                        TrainOptions(progress=False, inject_nonfinite=set(INJECT)))
            assert res.step == 3 and res.skipped_steps == 1
            refs[name] = load_checkpoint(res.last_checkpoint)
        proc.wait(timeout=480)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    stdout, stderr = (tmp / "stdout.txt").read_text(), (tmp / "stderr.txt").read_text()
    assert proc.returncode == 0, (stdout[-2000:], stderr[-4000:])
    results = {name: json.loads((tmp / f"{name}.json").read_text()) for name in JOBS}
    return {"refs": refs, "results": results, "stdout": stdout, "stderr": stderr, "job_stdout": _by_job(stdout)}


@pytest.mark.slow
def test_ddp_matches_single_process(ddp_runs, engine_data):
    refs, result = ddp_runs["refs"], ddp_runs["results"]["ddp"]
    assert result["world_size"] == 2
    assert result["train"]["step"] == 3 and result["train"]["skipped_steps"] == 1
    ddp_ckpt = load_checkpoint(result["train"]["last_checkpoint"])
    assert ddp_ckpt["world_size"] == 2 and len(ddp_ckpt["rng"]) == 2

    ddp = _float_state(ddp_ckpt["model"])
    acc2 = _float_state(refs["acc2"]["model"])
    b2 = _float_state(refs["b2"]["model"])
    torch.manual_seed(0)  # the trainer's init: manual_seed(train.seed) then build_model
    init = _float_state(build_model(engine_config(*DDP_EXTRA)).state_dict())
    assert ddp.keys() == acc2.keys() == init.keys()

    worst = max((float((ddp[k] - acc2[k]).abs().max()), k) for k in ddp)
    assert worst[0] <= 1e-6, f"DDP vs 1-process accumulate=2: max |diff| {worst[0]:.3g} at {worst[1]}"
    moved = max(float((acc2[k] - init[k]).abs().max()) for k in acc2)
    assert moved > 1e-4, "the parameters barely moved: the comparison would be vacuous"

    num = math.sqrt(sum(float(((ddp[k] - init[k]) - (b2[k] - init[k])).pow(2).sum()) for k in ddp))
    den = math.sqrt(sum(float((b2[k] - init[k]).pow(2).sum()) for k in ddp))
    print(f"DDP vs batch-2: relative update difference {num / den:.3g}")
    assert num / den < 0.05

    # evaluation: 3 val samples over 2 ranks (2 + 1, no padding), counts summed = 1-process result
    tokens = [t for r in result["ranks"] for t in r["tokens"]]
    val = build_dataset(engine_config(), "val", str(engine_data))
    assert sorted(tokens) == sorted(rec.token for rec in val.records)
    model, cfg, _ = load_model(result["train"]["last_checkpoint"])
    single = evaluate_model(model, build_dataset(cfg, "val", str(engine_data)), cfg, progress=False, max_samples=0)
    ddp_eval = result["eval"]
    assert ddp_eval["num_samples"] == single["num_samples"] == 3
    for key in ("iou", "miou", "precision", "recall"):
        assert ddp_eval[key] == pytest.approx(single[key], rel=0, abs=1e-12), key
    assert len(ddp_eval["per_class_iou"]) == len(single["per_class_iou"])
    for a, b in zip(ddp_eval["per_class_iou"], single["per_class_iou"]):
        assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, abs=1e-12)


def test_ddp_without_unused_search_survives_an_empty_level_on_one_rank(ddp_runs):
    """The hybrid config (NeRF on) leaves no parameter unused, so DDP is built without the search (no torch
    warning about it); rank 1 runs every other training forward with θ = 1 (no query at V2..V4), the start-up
    probe's and step 2's included, while rank 0's levels are not empty: the zero-gradient terms keep every
    parameter in the graph, so DDP's reduction completes in every step."""
    result, stdout = ddp_runs["results"]["empty"], ddp_runs["job_stdout"]["empty"]
    assert result["train"]["step"] == 3 and result["train"]["status"] == "finished"
    ranks = result["ranks"]
    assert [r["find_unused_parameters"] for r in ranks] == [[False], [False]]
    # torch warns once per process: looked for in the whole run (no job of it builds DDP with a needless search)
    assert TORCH_UNUSED_WARNING not in ddp_runs["stderr"] and TORCH_UNUSED_WARNING not in ddp_runs["stdout"]
    assert "DDP: find_unused_parameters=True" not in stdout
    probe0, *steps0 = ranks[0]["train_queries"]
    probe1, *steps1 = ranks[1]["train_queries"]
    assert len(steps0) == len(steps1) == 3
    assert probe1[1:] == [0, 0, 0] and steps1[1][1:] == [0, 0, 0]  # the probe and step 2 of rank 1: empty levels
    assert all(min(s[1:]) > 0 for s in (probe0, *steps0)) and min(steps1[0][1:]) > 0


def test_ddp_searches_for_unused_parameters_only_where_the_config_leaves_some(ddp_runs):
    """The no-Transformer ablation leaves the FPN's finest map unread: the probe finds it, rank 0 names it,
    DDP is built with the search on both ranks and trains."""
    result, stdout = ddp_runs["results"]["ablation"], ddp_runs["job_stdout"]["ablation"]
    assert result["train"]["step"] == 2
    assert [r["find_unused_parameters"] for r in result["ranks"]] == [[True], [True]]
    line = next(l for l in stdout.splitlines() if l.startswith("DDP: find_unused_parameters=True"))
    assert "2 trainable parameter(s)" in line and "encoder.fpn.output_convs." in line
