"""``model.transformer.depth_cue``: a per-pixel depth distribution and what it says of each query's voxel, against
slow per-element references; the model and criterion wiring; the refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from helpers.tiny import tiny_batch, tiny_config
from hybridocc.geometry import CameraViews, project_points
from hybridocc.model.build import branch_needs_depth, build_criterion, build_model
from hybridocc.model.outputs import DepthDistribution, HybridOccOutput, LevelOutput, dense_prediction
from hybridocc.model.transformer.depth_cue import (
    IGNORE_BIN,
    bin_cdf,
    depth_bin_targets,
    depth_ce_per_sample,
    expected_depth,
    voxel_depth_evidence,
)


def test_bin_targets_take_each_cells_nearest_point():
    g = torch.Generator().manual_seed(0)
    depth = torch.rand(2, 3, 8, 12, generator=g) * 50.0
    depth[torch.rand(depth.shape, generator=g) < 0.7] = 0.0  # sparse
    depth[0, 0, :4, :4] = 0.0  # one cell without a point
    depth[1, 2, 4:8, 8:12] = 0.0
    depth[1, 2, 5, 9] = 45.0  # a cell whose only point lies beyond far
    far, bins = 40.0, 16
    got = depth_bin_targets(depth, (2, 3), bins, far)
    want = np.full((2, 3, 2, 3), IGNORE_BIN)
    for b, n, r, c in np.ndindex(want.shape):
        cell = depth[b, n, r * 4:(r + 1) * 4, c * 4:(c + 1) * 4].numpy().ravel()
        cell = cell[(cell > 0) & (cell < far)]
        if cell.size:
            want[b, n, r, c] = min(int(math.floor(cell.min() / (far / bins))), bins - 1)
    assert got.dtype == torch.int64
    np.testing.assert_array_equal(got.numpy(), want)
    assert got[0, 0, 0, 0] == IGNORE_BIN and got[1, 2, 1, 2] == IGNORE_BIN
    with pytest.raises(ValueError, match="must divide the depth image"):
        depth_bin_targets(depth, (3, 3), bins, far)


def test_depth_ce_is_the_mean_over_each_samples_supervised_cells():
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(2, 2, 5, 3, 4, generator=g, requires_grad=True)
    targets = torch.randint(0, 5, (2, 2, 3, 4), generator=g)
    targets[0, :, :2] = IGNORE_BIN
    targets[1] = IGNORE_BIN  # a sample without depth
    got = depth_ce_per_sample(logits, targets)
    cells = [(n, r, c) for n in range(2) for r in range(3) for c in range(4) if targets[0, n, r, c] != IGNORE_BIN]
    want0 = sum(float(F.cross_entropy(logits.detach()[0, n, :, r, c][None], targets[0, n, r, c][None]))
                for n, r, c in cells)
    assert got.shape == (2,)
    assert float(got[0].detach()) == pytest.approx(want0 / len(cells), rel=1e-6)
    assert float(got[1].detach()) == 0.0
    got.sum().backward()
    assert torch.isfinite(logits.grad).all() and logits.grad[1].abs().max() == 0


def _slow_cdf(p: np.ndarray, t: float, far: float) -> float:
    """P(depth < t) for a piecewise-uniform density on D equal bins of [0, far): integrate bin by bin."""
    width = far / len(p)
    total = 0.0
    for k, mass in enumerate(p):
        lo = k * width
        total += mass * min(max(t - lo, 0.0), width) / width
    return total


def test_bin_cdf_equals_the_piecewise_uniform_integral():
    g = torch.Generator().manual_seed(2)
    p = torch.rand(7, 6, generator=g, dtype=torch.float64).softmax(dim=1)
    far = 12.0
    t = torch.tensor([-1.0, 0.0, 0.7, 2.0, 5.3, 11.99, 30.0], dtype=torch.float64)
    got = bin_cdf(p, t, far)
    want = [_slow_cdf(p[i].numpy(), float(t[i]), far) for i in range(7)]
    np.testing.assert_allclose(got.numpy(), want, atol=1e-12)
    assert float(got[0]) == 0.0 and float(got[-1]) == pytest.approx(1.0)


def _views(batch_size: int = 2) -> CameraViews:
    return tiny_batch(batch_size).views  # 2 cameras (front / back) of 64 x 96 pixels


def test_voxel_evidence_equals_a_per_query_per_camera_loop():
    views = _views()
    g = torch.Generator().manual_seed(3)
    b, n, d, h, w = 2, 2, 10, 8, 12
    far, half = 20.0, 0.4
    prob = torch.rand(b, n, d, h, w, generator=g, dtype=torch.float64).softmax(dim=2)
    centers = torch.cat([torch.rand(30, 3, generator=g, dtype=torch.float64) * torch.tensor([24.0, 24.0, 4.0])
                         - torch.tensor([12.0, 12.0, 1.0]),
                         torch.tensor([[0.0, 0.0, 30.0]], dtype=torch.float64)])  # the last one: straight up, unseen
    qb = torch.randint(0, b, (31,), generator=g)
    got = voxel_depth_evidence(prob, centers, qb, views, half, far)
    uv, z, vis = project_points(centers.unsqueeze(1), views.grid2img[qb].double(), views.image_hw)
    want = np.zeros((31, 3))
    for i in range(31):
        rows = []
        for cam in range(n):
            if not vis[i, cam, 0]:
                continue
            col = min(int(uv[i, cam, 0, 0] * w), w - 1)
            row = min(int(uv[i, cam, 0, 1] * h), h - 1)
            p = prob[qb[i], cam, :, row, col].numpy()
            front = _slow_cdf(p, float(z[i, cam, 0]) - half, far)
            rows.append([front, _slow_cdf(p, float(z[i, cam, 0]) + half, far) - front, 1.0])
        if rows:
            want[i] = np.mean(rows, axis=0)
    assert got.shape == (31, 3)
    np.testing.assert_allclose(got.numpy(), want, atol=1e-12)
    assert (want[:, 2] == 1).sum() >= 10 and (want[:, 2] == 0).any()  # both kinds occur
    assert got[-1].abs().max() == 0


def test_a_surface_at_the_voxel_says_inside_and_one_in_front_says_front():
    views = _views(1)
    d, far = 20, 20.0
    center = torch.tensor([[0.0, 8.4, 0.0]])  # in front of CAM_FRONT at 8.4 m
    at = torch.zeros(1, 2, d, 4, 6)
    at[:, :, 8] = 1.0  # every pixel sees a surface at 8..9 m
    near = torch.zeros(1, 2, d, 4, 6)
    near[:, :, 3] = 1.0  # ... at 3..4 m
    qb = torch.zeros(1, dtype=torch.long)
    inside = voxel_depth_evidence(at, center, qb, views, 0.4, far)[0]
    hidden = voxel_depth_evidence(near, center, qb, views, 0.4, far)[0]
    torch.testing.assert_close(inside, torch.tensor([0.0, 0.8, 1.0]))  # 8.0..8.8 m of the 8..9 m bin
    torch.testing.assert_close(hidden, torch.tensor([1.0, 0.0, 1.0]))


def _cue_model(*extra: str):
    torch.manual_seed(0)
    cfg = tiny_config("model.nerf.enabled=false", "model.transformer.depth_cue=true", *extra)
    return cfg, build_model(cfg), build_criterion(cfg)


def test_the_cue_starts_as_the_model_without_it_and_trains():
    torch.manual_seed(0)
    plain = build_model(tiny_config("model.nerf.enabled=false"))
    cfg, model, crit = _cue_model()
    extra = set(model.state_dict()) - set(plain.state_dict())
    assert extra and all(k.startswith("depth_head.") or ".cue." in k for k in extra)
    model.load_state_dict(plain.state_dict(), strict=False)
    batch = tiny_batch()
    model.eval(), plain.eval()
    with torch.no_grad():
        torch.testing.assert_close(model(batch).levels[-1].prediction.logits,
                                   plain(batch).levels[-1].prediction.logits)
    model.train()
    out = model(batch)
    assert out.depth is not None and out.depth.logits.shape[:3] == (2, 2, cfg.model.transformer.depth_bins)
    terms = crit(out, batch)
    assert float(terms["depth_cue"]) > 0
    terms["total"].backward()
    missing = [n for n, p in model.named_parameters()
               if p.requires_grad and (p.grad is None or not torch.isfinite(p.grad).all())]
    assert missing == []
    assert all(lv.cue[2].weight.grad.abs().sum() > 0 for lv in model.transformer)  # the cue's embedding learns


def test_the_queries_read_the_depth_distribution():
    _, model, _ = _cue_model()
    for lv in model.transformer:
        torch.nn.init.normal_(lv.cue[2].weight)
    batch = tiny_batch()
    model.eval()
    with torch.no_grad():
        a = model(batch).levels[-1].prediction.logits
        torch.nn.init.normal_(model.depth_head.net[2].bias, std=5.0)  # another distribution, the same images
        b = model(batch).levels[-1].prediction.logits
    assert a.shape == b.shape and not torch.allclose(a, b)


def test_the_cue_weight_scales_its_term():
    batch = tiny_batch()
    totals = []
    for weight in (0.0, 2.0):
        cfg, model, crit = _cue_model(f"loss.depth_cue_weight={weight}")
        terms = crit(model(batch), batch)
        totals.append((float(terms["total"]), float(terms["depth_cue"]), float(terms["loss_exp"])))
    (t0, c0, e0), (t2, c2, e2) = totals
    assert t0 == pytest.approx(e0) and c0 == pytest.approx(c2)
    assert t2 == pytest.approx(e2 + 2.0 * c2)


def test_the_criterion_refuses_a_batch_without_matching_depth():
    _, model, crit = _cue_model()
    batch = tiny_batch()
    out = model(batch)
    batch.depth = batch.depth[:, :1]
    with pytest.raises(ValueError, match="LiDAR depth"):
        crit(out, batch)


def test_refusals_and_where_the_cue_is_not_read():
    with pytest.raises(ValueError, match="depth_cue=false"):
        build_model(tiny_config("model.arch=surroundocc", "model.transformer.depth_cue=true"))
    model = build_model(tiny_config("model.transformer.enabled=false", "model.transformer.depth_cue=true"))
    assert model.depth_head is None
    assert branch_needs_depth(tiny_config("model.nerf.enabled=false", "model.transformer.depth_cue=true"))
    assert not branch_needs_depth(tiny_config("model.nerf.enabled=false"))


def test_expected_depth_is_the_mean_over_bin_centres():
    logits = torch.full((1, 1, 4, 1, 2), -1e9)
    logits[0, 0, 1, 0, 0] = 0.0  # all mass in bin 1 of [0, 8): centre 3 m
    logits[0, 0, 2:, 0, 1] = 0.0  # half in bin 2 (5 m), half in bin 3 (7 m)
    torch.testing.assert_close(expected_depth(logits, 8.0), torch.tensor([[[[3.0, 6.0]]]]))


class _ConstantDepth(nn.Module):
    """A model whose finest level predicts empty everywhere and whose depth cue puts every cell at bin ``k``."""

    def __init__(self, grid, num_classes: int, bins: int, k: int, far: float, stride: int):
        super().__init__()
        self.grid, self.num_classes, self.bins, self.k, self.far, self.stride = grid, num_classes, bins, k, far, stride
        self.depth_head = nn.Identity()  # what the evaluation looks for: the model has a depth cue

    def forward(self, batch) -> HybridOccOutput:
        b, n, hh, ww = batch.depth.shape
        logits = torch.full((b, n, self.bins, hh // self.stride, ww // self.stride), -1e9)
        logits[:, :, self.k] = 0.0
        occ = torch.zeros(b, self.num_classes, *self.grid.shape)
        occ[:, 0] = 10.0
        return HybridOccOutput([LevelOutput(), LevelOutput(), LevelOutput(),
                                LevelOutput(prediction=dense_prediction(occ, self.grid))],
                               DepthDistribution(logits, self.far))


def test_eval_writes_the_cues_depth_error(engine_data):
    from tests.helpers.engine_data import engine_config

    from hybridocc.data.batch import collate
    from hybridocc.data.datasets import build_dataset
    from hybridocc.engine.evaluate import evaluate_model
    from hybridocc.model.build import build_grid

    cfg = engine_config()
    val = build_dataset(cfg, "val", str(engine_data))
    far, bins, k, stride = cfg.data.depth_max, 10, 3, 4
    model = _ConstantDepth(build_grid(cfg), cfg.data.num_classes, bins, k, far, stride)
    res = evaluate_model(model, val, cfg, progress=False, max_samples=0)
    centre = (k + 0.5) * far / bins
    errors = []
    for i in range(len(val)):  # every cell's nearest LiDAR point, one cell at a time
        depth = collate([val[i]]).depth[0].numpy()
        n, hh, ww = depth.shape
        for c, r, q in np.ndindex(n, hh // stride, ww // stride):
            cell = depth[c, r * stride:(r + 1) * stride, q * stride:(q + 1) * stride].ravel()
            cell = cell[(cell > 0) & (cell < far)]
            if cell.size:
                errors.append(abs(centre - cell.min()) / cell.min())
    assert errors and res["depth_cue"]["cells"] == len(errors)
    assert res["depth_cue"]["abs_rel"] == pytest.approx(float(np.mean(errors)), rel=1e-6)
    assert {"abs_rel", "rmse", "delta1", "cells"} == set(res["depth_cue"])


def test_eval_of_a_model_without_the_cue_writes_none(engine_data):
    from tests.helpers.engine_data import engine_config

    from hybridocc.data.datasets import build_dataset
    from hybridocc.engine.evaluate import evaluate_model
    from hybridocc.model.build import build_grid

    cfg = engine_config()
    model = _ConstantDepth(build_grid(cfg), cfg.data.num_classes, 10, 3, cfg.data.depth_max, 4)
    model.depth_head = None
    res = evaluate_model(model, build_dataset(cfg, "val", str(engine_data)), cfg, progress=False, max_samples=0)
    assert "depth_cue" not in res


def test_eval_prints_the_cue():
    from hybridocc.cli import _print_eval

    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        _print_eval({"num_samples": 2, "iou": 0.5, "miou": 0.25,
                     "depth_cue": {"abs_rel": 0.125, "rmse": 2.0, "delta1": 0.75, "cells": 40}})
    assert "depth cue (mean of its distribution): AbsRel 0.1250" in buf.getvalue()
