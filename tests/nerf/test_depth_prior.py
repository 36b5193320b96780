"""``model.nerf.depth_prior``: the density field also reads the depth cue's distribution at each point. The
evidence against a slow per-point reference; the field's inputs and what changes them; the refusals."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from helpers.tiny import tiny_batch, tiny_config
from hybridocc.model.build import build_criterion, build_model
from hybridocc.model.nerf.branch import DEPTH_PRIOR_CHANNELS
from hybridocc.model.outputs import DepthDistribution, LevelTargets
from hybridocc.model.transformer.depth_cue import CameraDepth, point_depth_evidence


def _slow_evidence(prob: np.ndarray, camera: int, point: np.ndarray, cam2img: np.ndarray, hw, far: float):
    """(F(z), p_k(z), seen) of one point in one camera: project it, take its map cell, integrate bin by bin."""
    b_n, d, h, w = prob.shape
    z = point[2]
    if z <= 1e-5:
        return [0.0, 0.0, 0.0]
    pix = cam2img[camera, :3, :3] @ point + cam2img[camera, :3, 3]
    u, v = pix[0] / pix[2] / hw[1], pix[1] / pix[2] / hw[0]
    if not (0 < u < 1 and 0 < v < 1):
        return [0.0, 0.0, 0.0]
    p = prob[camera, :, min(int(v * h), h - 1), min(int(u * w), w - 1)]
    width = far / d
    cdf = sum(mass * min(max(z - k * width, 0.0), width) / width for k, mass in enumerate(p))
    at = p[min(int(z // width), d - 1)] if z < far else 0.0
    return [cdf, at, 1.0]


def test_point_evidence_equals_a_per_point_loop():
    views = tiny_batch().views  # 2 samples x 2 cameras (front / back) of 64 x 96 pixels
    g = torch.Generator().manual_seed(4)
    b, n, d, h, w, far = 2, 2, 12, 8, 12, 24.0
    prob = torch.rand(b, n, d, h, w, generator=g, dtype=torch.float64).softmax(dim=2)
    points = torch.rand(60, 3, generator=g, dtype=torch.float64) * torch.tensor([20.0, 12.0, 34.0]) \
        - torch.tensor([10.0, 6.0, 4.0])  # some behind the camera, some outside the image, some beyond far
    camera = torch.randint(0, b * n, (60,), generator=g)
    got = point_depth_evidence(prob, camera, points, views.cam2img.double(), views.image_hw, far)
    c2i = views.cam2img.double().reshape(b * n, 4, 4).numpy()
    flat = prob.reshape(b * n, d, h, w).numpy()
    want = np.array([_slow_evidence(flat, int(camera[i]), points[i].numpy(), c2i, views.image_hw, far)
                     for i in range(60)])
    assert got.shape == (60, 3)
    np.testing.assert_allclose(got.numpy(), want, atol=1e-12)
    seen = want[:, 2] == 1
    assert seen.sum() >= 10 and (~seen).sum() >= 10  # both kinds occur
    assert (want[seen, 0] > 0).any() and (want[seen, 0] < 1).any()


def test_camera_depth_is_the_detached_softmax():
    views = tiny_batch().views
    logits = torch.randn(2, 2, 6, 4, 6, requires_grad=True)
    cd = CameraDepth.of(logits, 18.0, views)
    assert not cd.probability.requires_grad
    torch.testing.assert_close(cd.probability, logits.detach().softmax(dim=2))
    with pytest.raises(ValueError, match="like the views"):
        CameraDepth.of(logits[:1], 18.0, views)


def _prior_model(*extra: str):
    torch.manual_seed(0)
    cfg = tiny_config("model.transformer.depth_cue=true", "model.nerf.depth_prior=true", *extra)
    return cfg, build_model(cfg), build_criterion(cfg)


def test_the_field_reads_the_cue_and_trains():
    cfg, model, crit = _prior_model()
    plain = build_model(tiny_config("model.transformer.depth_cue=true"))
    field, plain_field = model.branch.fields[0], plain.branch.fields[0]
    assert field.mlp.feat_dim == plain_field.mlp.feat_dim + DEPTH_PRIOR_CHANNELS
    batch = tiny_batch()
    model.train()
    out = model(batch)
    terms = crit(out, batch)
    terms["total"].backward()
    missing = [n for n, p in model.named_parameters()
               if p.requires_grad and (p.grad is None or not torch.isfinite(p.grad).all())]
    assert missing == []
    # the depth head is trained by its CE alone: the field reads the distribution detached
    branch, grid = model.branch, model.grids[1]
    logits = torch.randn(2, 2, 8, 16, 24, requires_grad=True)
    feats = torch.randn(2, 2, branch.feat_channels, 16, 24, requires_grad=True)
    labels = torch.zeros(2, *grid.shape, dtype=torch.long)
    labels[:, :, :, 0] = 11
    targets = LevelTargets(labels, batch.depth, None, None)
    out = branch(1, feats, batch.views, grid, None, targets, depth=DepthDistribution(logits, 40.0))
    out.loss.value.backward()
    assert feats.grad is not None and feats.grad.abs().sum() > 0
    assert logits.grad is None


def test_another_distribution_changes_the_fields_density():
    _, model, _ = _prior_model()
    model.eval()
    branch = model.branch
    batch = tiny_batch()
    feats = torch.randn(2, 2, branch.feat_channels, 16, 24)
    logits = torch.zeros(2, 2, 8, 16, 24)
    grid = model.grids[-1]
    occupancy = []
    with torch.no_grad():
        for k in (1, 6):  # every cell sees its surface in bin 1, then in bin 6
            peaked = logits.clone()
            peaked[:, :, k] = 20.0
            occupancy.append(branch.propose(2, feats, batch.views, grid,
                                            sphere=branch.build_sphere(feats, batch.views, 2,
                                                                       DepthDistribution(peaked, 40.0))))
    assert occupancy[0].shape == occupancy[1].shape and not torch.allclose(occupancy[0], occupancy[1])


def test_refusals():
    with pytest.raises(ValueError, match="depth_cue=true"):
        build_model(tiny_config("model.nerf.depth_prior=true"))
    # without the Transformer (which holds the cue) the switch is not read, as the cue's own
    model = build_model(tiny_config("model.transformer.enabled=false", "model.nerf.depth_prior=true"))
    assert not model.branch.depth_prior and model.depth_head is None
    _, model, _ = _prior_model()
    batch = tiny_batch()
    feats = torch.randn(2, 2, model.branch.feat_channels, 16, 24)
    with pytest.raises(ValueError, match="depth cue's distribution"):
        model.branch.build_sphere(feats, batch.views, 0)
