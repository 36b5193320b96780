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
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
import torch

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


def _float_state(sd: dict) -> dict:
    return {k: v.double() for k, v in sd.items() if v.is_floating_point()}


@pytest.mark.slow
def test_ddp_matches_single_process(engine_data, tmp_path):
    out = tmp_path / "ddp.json"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "tests.engine.ddp_worker", str(engine_data), str(tmp_path / "ddp"), str(out),
           "--inject", ",".join(map(str, sorted(INJECT))), *DDP_EXTRA]
    proc = subprocess.Popen(cmd, cwd=REPO, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        # the 1-process references train here while the 2 ranks start up
        refs = {}
        for name, extra in (("acc2", "train.accumulate=2"), ("b2", "train.batch_size=2")):
            res = train(engine_config(*DDP_EXTRA, extra), tmp_path / name, str(engine_data),
                        TrainOptions(progress=False, inject_nonfinite=set(INJECT)))
            assert res.step == 3 and res.skipped_steps == 1
            refs[name] = load_checkpoint(res.last_checkpoint)
        log, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, log[-4000:]
    result = json.loads(out.read_text())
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
