"""benchmarks/profile_train_step.py: the disjoint per-component timer (against a fake clock), and one real
demo-configuration step end to end (components add up to the step, every component is seen, the --set
override reaches the config, the patches are removed)."""

from __future__ import annotations

import json

import pytest
import torch

import hybridocc  # noqa: F401  (compat shim)
from tests.helpers.bench_scripts import load_benchmark


def _script():
    return load_benchmark("profile_train_step")


def test_nested_spans_charge_self_time_only():
    mod = _script()
    clock = iter([0.0, 1.0, 3.0, 4.0, 4.5, 10.0, 20.0, 21.0])
    timer = mod.StepTimer()
    timer._now = lambda: next(clock)
    with timer.span("outer"):          # 0 .. 10
        with timer.span("a"):          # 1 .. 3
            pass
        with timer.span("b"):          # 4 .. 4.5
            pass
    with timer.span("a"):              # 20 .. 21
        pass
    got = timer.take()
    # the slow, obvious form: outer's self time = its span minus its children's spans
    assert got == {"outer": 10.0 - (3.0 - 1.0) - (4.5 - 4.0), "a": 2.0 + 1.0, "b": 0.5}
    assert timer.take() == {}


def test_table_order_and_shares():
    mod = _script()
    ms = {"backward": 50.0, "V2 NeRF rays": 10.0, "encoder": 20.0, "V1 SCA": 5.0, "V2 SCA": 5.0, "optimizer": 10.0}
    table = mod.format_table(ms, "t")
    names = [line.split("  ")[0] for line in table.splitlines()[3:-2]]
    assert names == ["encoder", "V1 SCA", "V2 SCA", "V2 NeRF rays", "backward", "optimizer"]
    assert "50.0%" in table and table.splitlines()[-1].split()[-2] == "100.0"


@pytest.mark.slow
def test_one_demo_step_end_to_end(tmp_path, capsys):
    mod = _script()
    backward = torch.Tensor.backward
    out = tmp_path / "profile.json"
    assert mod.main(["--steps", "1", "--warmup", "0", "--scenes", "1", "--threads", "1",
                     "--set", "model.nerf.proposals=fast", "--json", str(out)]) == 0
    assert torch.Tensor.backward is backward  # patches removed
    payload = json.loads(out.read_text())
    comps = payload["components_ms"]
    assert payload["resolved"] == {"model.nerf.proposals": "'fast'"}
    expected = {"encoder", "forward other", "criterion", "backward", "optimizer", "step other",
                *(f"V{l} SCA" for l in (1, 2, 3, 4)), *(f"V{l} transformer other" for l in (1, 2, 3, 4)),
                "V1 conv (dense)", *(f"V{l} conv (sparse)" for l in (2, 3, 4)),
                *(f"V{l} NeRF {p}" for l in (2, 3, 4) for p in ("sphere maps", "rays", "loss", "propose"))}
    assert set(comps) == expected
    assert all(v >= 0 for v in comps.values()) and comps["backward"] > 0 and comps["encoder"] > 0
    # disjoint components add up to the measured step (the loop around them is all that is left out)
    assert payload["step_ms"] == pytest.approx(sum(comps.values()))
    assert payload["step_ms"] <= payload["wall_ms"][0] <= payload["step_ms"] + 50.0
    assert set(payload["queries_per_sample"]) == {"V2", "V3", "V4"}  # the sparse levels
    assert set(payload["propose_points_per_sample"]) == {"V2", "V3", "V4"}
    assert {"cpu", "isa", "bf16_native"} <= set(payload["machine"])
    assert all(v > 0 for v in payload["queries_per_sample"].values())
    printed = capsys.readouterr().out
    assert "step total" in printed and "model.nerf.proposals='fast'" in printed and "propose field points" in printed


def test_bad_arguments():
    mod = _script()
    with pytest.raises(SystemExit):
        mod.main(["--steps", "0"])


def test_checkpoint_weights_are_loaded_and_a_wrong_one_is_refused(tmp_path):
    from tests.helpers.engine_data import GRID_HI, GRID_LO, GRID_SHAPE, IMAGE_HW, engine_config

    from hybridocc.engine.distributed import init_distributed
    from hybridocc.engine.trainer import Trainer, TrainOptions
    from hybridocc.geometry import VoxelGrid
    from hybridocc.synth import generate_dataset

    mod = _script()
    data = tmp_path / "data"
    generate_dataset(data, 1, 1, 0, VoxelGrid(tuple(GRID_LO), tuple(GRID_HI), GRID_SHAPE), image_hw=IMAGE_HW,
                     workers=1, progress=False)

    def trainer(name, *extra):
        cfg = engine_config("train.check_samples=0", *extra)
        return Trainer(cfg, tmp_path / name, str(data), TrainOptions(progress=False), init_distributed("cpu"))

    source, target = trainer("a"), trainer("b")
    state = {k: v + 1.0 if v.is_floating_point() else v for k, v in source.model.state_dict().items()}
    torch.save({"model": state, "step": 7}, tmp_path / "ckpt.pt")
    mod.load_weights(target, str(tmp_path / "ckpt.pt"))
    for k, v in target.model.state_dict().items():
        assert torch.equal(v, state[k]), k
    other = trainer("c", "model.nerf.enabled=true")
    with pytest.raises(SystemExit, match="does not fit the profiled configuration"):
        mod.load_weights(other, str(tmp_path / "ckpt.pt"))
    for t in (source, target, other):
        t.lock.release()
