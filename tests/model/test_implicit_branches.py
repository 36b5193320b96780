"""Implicit branches by name: ``model.implicit.kind`` resolved by ``build.IMPLICIT_BRANCHES``, its relation to
``model.nerf.enabled``, what the data and the demo learn from the branch, the NeRF model built exactly as
pinned, and a toy branch added to the table at run time and trained through ``hybridocc train``."""

from __future__ import annotations

import hashlib
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from tests.helpers.tiny import tiny_batch, tiny_config

from hybridocc.config import from_stored, load_config, to_dict
from hybridocc.model import build
from hybridocc.model.build import branch_needs_depth, build_model, implicit_kind
from hybridocc.model.nerf import NerfBranch
from hybridocc.model.outputs import BranchLoss, BranchOutput


# ------------------------------------------------------------------------------------ the NeRF model, pinned
def _fingerprint(cfg, seed: int = 0) -> dict:
    """build_model(cfg) under torch.manual_seed(seed): the state_dict's layout (names, shapes, dtypes, in order),
    two sums over its finite tensors' values, and the next three draws of the global RNG after the build."""
    torch.manual_seed(seed)
    model = build_model(cfg)
    after = torch.rand(3, dtype=torch.float64).tolist()
    sd = model.state_dict()
    layout = hashlib.sha256("\n".join(f"{k}:{tuple(v.shape)}:{v.dtype}" for k, v in sd.items()).encode()).hexdigest()
    finite = [(i, v) for i, v in enumerate(sd.values()) if v.is_floating_point() and bool(torch.isfinite(v).all())]
    weighted = sum((i + 1) * float(v.double().sum()) for i, v in finite)
    absum = sum(float(v.double().abs().sum()) for _, v in finite)
    return {"n": len(sd), "layout": layout, "weighted": weighted, "absum": absum, "after": after}


PINNED = {  # computed with the builder that called NerfBranch(...) from build_model itself
    (): {"n": 321, "layout": "3a4654d8ac080e85e14cbf9f4f65e30ddeb21c4a2288952a53387973e4a70425",
         "weighted": 851589.6803626802, "absum": 267660.7218547779,
         "after": [0.027518639646854748, 0.7484887023536436, 0.3175952549022425]},
    ("model.transformer.enabled=false", "model.nerf.sphere_unet=true", "model.nerf.shared_field=true"): {
        "n": 231, "layout": "8aeea9941f355348e899bf6250064e4a01378a141ff77db40b772772c9aa1574",
        "weighted": 1009683.4004688967, "absum": 274170.5948981795,
        "after": [0.7907396603814288, 0.6092678918564352, 0.5526052587811195]},
    ("model.nerf.enabled=false",): {
        "n": 302, "layout": "6f30f447ce17c5d697b7b534979d4dca8e6b44459f3eb7fdf759eecf597aa8c0",
        "weighted": 856291.9811160503, "absum": 263665.7415722036,
        "after": [0.538700171610384, 0.6046681616735874, 0.9229654665210439]},
}


@pytest.mark.parametrize("overrides", list(PINNED), ids=["synthetic", "no-transformer-unet-shared", "no-nerf"])
def test_the_synthetic_model_is_built_as_pinned(overrides):
    """Same parameters and buffers in the same order, the same initial values and the same RNG draws after the
    build (so the same forward) as the builder that constructed the NeRF branch itself."""
    got, want = _fingerprint(load_config("synthetic", overrides=list(overrides))), PINNED[overrides]
    assert (got["n"], got["layout"]) == (want["n"], want["layout"])
    assert got["weighted"] == pytest.approx(want["weighted"], rel=1e-9)
    assert got["absum"] == pytest.approx(want["absum"], rel=1e-9)
    assert got["after"] == want["after"]


def test_kind_none_is_the_nerf_switch_off():
    torch.manual_seed(0)
    off = build_model(tiny_config("model.nerf.enabled=false")).state_dict()
    torch.manual_seed(0)
    none = build_model(tiny_config("model.implicit.kind=none"))
    assert none.branch is None
    assert list(off) == list(none.state_dict())
    assert all(torch.equal(off[k], v) for k, v in none.state_dict().items())
    assert implicit_kind(tiny_config()) == "nerf"
    assert implicit_kind(tiny_config("model.nerf.enabled=false")) == "none"
    assert implicit_kind(tiny_config("model.implicit.kind=none", "model.nerf.enabled=false")) == "none"
    assert isinstance(build_model(tiny_config("model.implicit.kind=nerf")).branch, NerfBranch)


def test_unknown_and_contradictory_kinds_are_refused(monkeypatch):
    with pytest.raises(ValueError, match=r"model.implicit.kind='gaussian': expected one of none, nerf"):
        build_model(tiny_config("model.implicit.kind=gaussian"))
    with pytest.raises(ValueError, match=r"model.implicit.kind='gaussian'"):
        branch_needs_depth(tiny_config("model.implicit.kind=gaussian"))
    monkeypatch.setitem(build.IMPLICIT_BRANCHES, "toy", ToyBranch)
    with pytest.raises(ValueError, match=r"model.nerf.enabled=false .* contradicts model.implicit.kind=toy"):
        build_model(tiny_config("model.implicit.kind=toy", "model.nerf.enabled=false"))


def test_the_data_loads_depth_for_a_branch_that_needs_it(monkeypatch):
    monkeypatch.setitem(build.IMPLICIT_BRANCHES, "toy", ToyBranch)
    assert branch_needs_depth(tiny_config()) is True
    assert branch_needs_depth(tiny_config("model.nerf.enabled=false")) is False
    assert branch_needs_depth(tiny_config("model.implicit.kind=none")) is False
    assert branch_needs_depth(tiny_config("model.implicit.kind=toy")) is False
    assert branch_needs_depth(load_config("surroundocc")) is False  # the baseline has no implicit branch


def test_stored_configs_without_the_kind_load_as_they_were_trained():
    for extra, kind in (((), "nerf"), (("model.nerf.enabled=false",), "none")):
        data = to_dict(tiny_config(*extra))
        del data["model"]["implicit"]
        cfg = from_stored(data, "stored")
        assert cfg.model.implicit.kind == "nerf" and implicit_kind(cfg) == kind


def test_the_nerf_branch_output_carries_its_rendered_depth():
    torch.manual_seed(0)
    model = build_model(tiny_config()).eval()
    assert model.branch.depth_range == (0.5, 20.0)
    with torch.no_grad():
        out = model(tiny_batch(), diagnose=(3,), ray_budget=8)
    rays, diag = out.levels[3].rendered, out.levels[3].diagnostics
    assert rays is not None and out.levels[2].rendered is None
    assert torch.equal(rays.depth_pred, diag.depth_pred) and torch.equal(rays.ray_pixel, diag.ray_pixel)
    assert torch.equal(rays.ray_camera, diag.ray_camera) and torch.equal(rays.depth_inside, diag.depth_inside)


# ------------------------------------------------------------------------------------------- a toy branch
class ToyBranch(nn.Module):
    """The same occupancy at every voxel of a level: sigmoid(w · mean image feature + b); its loss (term
    ``toy``) is the BCE of that logit against the level's occupied fraction. Reads no config section and no
    depth, renders nothing."""

    needs_depth = False
    depth_range = None
    INIT_BIAS = -3.0

    def __init__(self, feat_channels: int, level_ids: tuple[int, ...] = (1, 2, 3)):
        super().__init__()
        self.level_ids = tuple(level_ids)
        self.score = nn.Linear(feat_channels, 1)
        nn.init.zeros_(self.score.weight)
        nn.init.constant_(self.score.bias, self.INIT_BIAS)
        self.calls = 0

    @classmethod
    def from_config(cls, cfg, feat_channels: int, grid) -> "ToyBranch":
        return cls(feat_channels)

    def forward(self, level, features, views, grid, guide, targets) -> BranchOutput:
        self.calls += 1
        logit = self.score(features.float().mean(dim=(1, 3, 4)))[:, 0]  # (B, N, C, h, w) -> (B, C) -> (B,)
        occupancy = torch.sigmoid(logit).detach().view(-1, 1, 1, 1).expand(-1, *grid.shape).contiguous()
        loss = None
        if self.training and targets is not None and targets.labels is not None:
            labels = targets.labels
            known = (labels != 255).float().sum(dim=(1, 2, 3))
            occupied = ((labels >= 1) & (labels <= 254)).float().sum(dim=(1, 2, 3))
            value = F.binary_cross_entropy_with_logits(logit, occupied / known.clamp_min(1.0))
            loss = BranchLoss(value, {"toy": value.detach()})
        return BranchOutput(occupancy, loss)


def test_a_toy_branch_added_to_the_table_trains_through_hybridocc_train(monkeypatch, tmp_path, engine_data):
    from tests.helpers.engine_cli import train_args

    from hybridocc import cli, demo
    from hybridocc.engine.checkpoint import latest_checkpoint
    from hybridocc.engine.logging import read_log

    built: list[ToyBranch] = []

    class Recorded(ToyBranch):
        @classmethod
        def from_config(cls, cfg, feat_channels, grid):
            built.append(super().from_config(cfg, feat_channels, grid))
            return built[-1]

    monkeypatch.setitem(build.IMPLICIT_BRANCHES, "toy", Recorded)
    data, run = engine_data, tmp_path / "run"
    rc = cli.main(train_args(data, run, "model.nerf.enabled=true", "model.implicit.kind=toy", "train.max_steps=2"))
    assert rc == 0
    assert built and built[0].calls > 0
    logged = [r for r in read_log(run / "log.jsonl") if r["kind"] == "train"]
    assert logged and all(f"toy_{l}" in r and "loss_imp" in r for r in logged for l in (2, 3, 4))
    assert not any(k.startswith(("silog", "bce")) for r in logged for k in r)  # no NeRF in the run
    state = torch.load(latest_checkpoint(run), map_location="cpu", weights_only=False)["model"]
    assert not any(k.startswith("branch.fields") for k in state)
    assert float(state["branch.score.bias"]) != ToyBranch.INIT_BIAS  # its loss trained it

    model = build_model(tiny_config("model.implicit.kind=toy")).eval()  # still in the table
    assert isinstance(model.branch, Recorded)
    assert demo._render_camera_depth(model, tiny_batch(), None) is None  # it renders no depth
