"""eval.bf16: evaluate_model runs the forward under bf16 autocast; benchmarks/bf16_parity.py evaluates a
checkpoint both ways."""

from __future__ import annotations

import json

import torch
from torch import nn

from tests.helpers.bench_scripts import load_benchmark
from tests.helpers.engine_data import engine_config

from hybridocc.data.datasets import build_dataset
from hybridocc.engine.checkpoint import checkpoint_path
from hybridocc.engine.evaluate import evaluate_model
from hybridocc.model.build import build_grid
from hybridocc.model.outputs import HybridOccOutput, LevelOutput, dense_prediction


class AutocastProbe(nn.Module):
    """Predicts empty everywhere and records whether each forward ran under CPU autocast (and its dtype)."""

    def __init__(self, grid, num_classes):
        super().__init__()
        self.grid, self.num_classes, self.seen = grid, num_classes, []
        self.anchor = nn.Parameter(torch.zeros(()))

    def forward(self, batch):
        on = torch.is_autocast_enabled("cpu")
        self.seen.append((on, torch.get_autocast_dtype("cpu") if on else None))
        logits = torch.zeros(batch.batch_size, self.num_classes, *self.grid.shape)
        logits[:, 0] = 1.0
        return HybridOccOutput([LevelOutput(dense_prediction(logits, self.grid))])


def test_eval_bf16_autocasts_the_forward(engine_data):
    for flag, want in (("false", (False, None)), ("true", (True, torch.bfloat16))):
        cfg = engine_config(f"eval.bf16={flag}")
        model = AutocastProbe(build_grid(cfg), cfg.data.num_classes)
        evaluate_model(model, build_dataset(cfg, "val", str(engine_data)), cfg, progress=False)
        assert model.seen and all(s == want for s in model.seen)


def test_bf16_parity_script_evaluates_both_ways(finished_run, engine_data, tmp_path, capsys):
    mod = load_benchmark("bf16_parity")
    ckpt = checkpoint_path(finished_run, 4)
    res = mod.parity(str(ckpt), str(engine_data), max_samples=1)
    assert res["fp32"]["num_samples"] == res["bf16"]["num_samples"] == 1
    assert set(res["diff"]) >= {"iou", "miou"}
    assert abs(res["diff"]["iou"]) <= 0.05  # a tiny 4-step model: bf16 labels agree closely with fp32
    out_json = tmp_path / "parity.json"
    assert mod.main(["--checkpoint", str(ckpt), "--data", str(engine_data), "--max-samples", "1",
                     "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    assert "fp32: iou" in out and "bf16: iou" in out and "bf16 - fp32 miou" in out
    assert json.loads(out_json.read_text())["fp32"]["num_samples"] == 1


def test_eval_bf16_warns_where_the_cpu_has_no_native_bf16(engine_data, monkeypatch):
    import warnings

    from hybridocc.ops import precision

    cfg = engine_config("eval.bf16=true")
    dataset = build_dataset(cfg, "val", str(engine_data))
    for native in (True, False):
        monkeypatch.setattr(precision, "_cpu_native", lambda dtype, native=native: native)
        monkeypatch.setattr(precision, "_WARNED", set())
        model = AutocastProbe(build_grid(cfg), cfg.data.num_classes)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            evaluate_model(model, dataset, cfg, progress=False, max_samples=1)
        slow = [str(w.message) for w in caught if "eval.bf16=true" in str(w.message)]
        assert len(slow) == (0 if native else 1)
        assert model.seen and all(s == (True, torch.bfloat16) for s in model.seen)  # bf16 all the same
