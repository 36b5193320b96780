"""The NeRF branch's gradient into the image encoder at initialisation stays bounded, measured where it
matters: the demo's model, loss and data (the first four training scenes of the demo benchmark, generated
here), two seeds."""

from __future__ import annotations

import pytest
import torch

from hybridocc.data.batch import collate
from hybridocc.data.datasets import build_dataset
from hybridocc.demo import demo_config
from hybridocc.geometry import grid_by_name
from hybridocc.model.build import build_criterion, build_model
from hybridocc.model.diagnostics import branch_gradient_ratio
from hybridocc.synth import generate_dataset

pytestmark = pytest.mark.usefixtures("single_thread")  # tests/nerf/conftest.py


@pytest.fixture(scope="module")
def demo_scenes(tmp_path_factory):
    """The demo benchmark's first 4 training scenes (its data seed 0; a scene does not depend on the count),
    and 1 val scene."""
    out = tmp_path_factory.mktemp("demo_data")
    generate_dataset(out, 4, 1, 0, grid_by_name("small"), progress=False)
    return out


def _ratio(data, seed: int, *extra: str) -> float:
    cfg = demo_config(data, 1080, [f"train.seed={seed}", *extra])
    torch.manual_seed(seed)
    model, crit = build_model(cfg), build_criterion(cfg)
    ds = build_dataset(cfg, "train", root=str(data))
    return branch_gradient_ratio(model, crit, collate([ds[2 * seed], ds[2 * seed + 1]]))["ratio"]


def test_default_field_bounds_the_encoder_gradient_ratio_at_init(demo_scenes):
    """‖β ∇L_imp‖ / ‖∇L_exp‖ on the encoder at step 0, seeds 0 and 1 of the demo. The default (the paper's
    Kaiming output layer) measures 3.7 / 1.4 (seed 2: 2.9): bounded at 5, so a field or loss change that brings
    back a spike of several times L_exp fails here. field_init=half keeps it at most 2 (1.1 / 0.7; seed 2:
    0.8), against the same batches, so the check tells the two apart; it is not the default because it costs
    NeRF-proposal recall on paired seeds (docs/performance.md). Of seeds 0-2, seed 0 has both largest ratios and
    seed 1 the smallest default / half margin (2.1x; seed 2: 3.6x), so seed 2 was the closest to no bound."""
    default = [_ratio(demo_scenes, seed) for seed in range(2)]
    half = [_ratio(demo_scenes, seed, "model.nerf.field_init=half") for seed in range(2)]
    assert max(default) <= 5.0, default
    assert max(half) <= 2.0, half
    assert all(d > 1.5 * h for d, h in zip(default, half)), (default, half)
    assert min(half) > 0.05, half  # bounded, not switched off: the branch still trains the encoder
