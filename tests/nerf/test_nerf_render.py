"""render_depth against the textbook formulas (slow loops) and hand-computed cases."""

from __future__ import annotations

import math

import pytest
import torch

from hybridocc.model.nerf import density_to_occupancy, render_depth


def reference_render(density: torch.Tensor, t: torch.Tensor, z: torch.Tensor,
                     intervals: str = "next") -> tuple[torch.Tensor, torch.Tensor]:
    """Obviously-correct loops over rays and samples, in float64. "next": delta_j = t_{j+1} - t_j
    (last 1e10); "previous": delta_j = t_j - t_{j-1}, delta_0 = t_0 (from the ray origin)."""
    r, n = density.shape
    depth = torch.zeros(r, dtype=torch.float64)
    weights = torch.zeros(r, n, dtype=torch.float64)
    for i in range(r):
        trans = 1.0
        for j in range(n):
            if intervals == "next":
                delta = float(t[i, j + 1] - t[i, j]) if j + 1 < n else 1e10
            else:
                delta = float(t[i, j] - t[i, j - 1]) if j > 0 else float(t[i, 0])
            alpha = 1.0 - math.exp(-float(density[i, j]) * delta)
            weights[i, j] = trans * alpha
            depth[i] += trans * alpha * float(z[i, j])
            trans *= 1.0 - alpha
    return depth, weights


@pytest.mark.parametrize("intervals", ["previous", "next"])
def test_matches_reference_random(intervals):
    g = torch.Generator().manual_seed(0)
    density = torch.rand(7, 9, generator=g, dtype=torch.float64) * 0.8
    t = torch.sort(torch.rand(7, 9, generator=g, dtype=torch.float64) * 20 + 1, dim=1).values
    z = t * 0.9
    d, w = render_depth(density, t, z, intervals=intervals)
    d_ref, w_ref = reference_render(density, t, z, intervals)
    torch.testing.assert_close(d, d_ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(w, w_ref, rtol=1e-10, atol=1e-10)


def test_default_is_the_papers_previous_interval():
    # The paper / SceneRF: delta_i = t_i - t_{i-1}, the first one measured from the ray origin.
    density = torch.tensor([[0.5, 1.0, 0.0]], dtype=torch.float64)
    t = torch.tensor([[1.0, 2.0, 4.0]], dtype=torch.float64)
    a1, a2 = 1 - math.exp(-0.5 * 1.0), 1 - math.exp(-1.0 * 1.0)  # deltas 1 (origin -> 1), 1, 2
    d, w = render_depth(density, t)
    torch.testing.assert_close(w, torch.tensor([[a1, (1 - a1) * a2, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(d, torch.tensor([a1 * 1 + (1 - a1) * a2 * 2], dtype=torch.float64))
    d_next, _ = render_depth(density, t, intervals="next")
    assert abs(float(d_next) - float(d)) > 1e-3  # the two conventions differ on this ray


def test_previous_interval_has_no_absorbing_last_sample():
    t = torch.linspace(2, 20, 16).repeat(3, 1)
    density = torch.zeros(3, 16)
    density[:, -1] = 1e-6
    d, w = render_depth(density, t)  # previous: the last sample's interval is 1.2 m, not 1e10
    assert float(w.sum(1).max()) < 1e-5 and float(d.max()) < 1e-3


def test_unknown_interval_convention_raises():
    with pytest.raises(ValueError, match="intervals"):
        render_depth(torch.zeros(1, 2), torch.ones(1, 2), intervals="midpoint")


def test_hand_computed_three_samples():
    # t = 1, 2, 4 ; sigma = 0.5, 1.0, 0 -> deltas 1, 2, 1e10
    density = torch.tensor([[0.5, 1.0, 0.0]], dtype=torch.float64)
    t = torch.tensor([[1.0, 2.0, 4.0]], dtype=torch.float64)
    a1 = 1 - math.exp(-0.5)
    a2 = 1 - math.exp(-2.0)
    w1 = a1
    w2 = math.exp(-0.5) * a2
    d, w = render_depth(density, t, intervals="next")
    torch.testing.assert_close(w, torch.tensor([[w1, w2, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(d, torch.tensor([w1 * 1 + w2 * 2], dtype=torch.float64))


@pytest.mark.parametrize("intervals", ["previous", "next"])
def test_one_opaque_sample_renders_its_depth(intervals):
    t = torch.linspace(1, 10, 10).unsqueeze(0)
    density = torch.zeros(1, 10)
    density[0, 4] = 1e4
    d, w = render_depth(density, t, intervals=intervals)
    assert abs(float(d) - float(t[0, 4])) < 1e-4
    assert abs(float(w[0, 4]) - 1.0) < 1e-6


@pytest.mark.parametrize("intervals", ["previous", "next"])
def test_weights_sum_at_most_one(intervals):
    g = torch.Generator().manual_seed(1)
    density = torch.rand(200, 32, generator=g) * torch.rand(200, 1, generator=g) * 5
    t = torch.sort(torch.rand(200, 32, generator=g) * 50, dim=1).values
    _, w = render_depth(density, t, intervals=intervals)
    assert (w >= 0).all()
    assert (w.sum(1) <= 1 + 1e-6).all()


def test_zero_density_renders_zero_and_last_sample_absorbs():
    t = torch.linspace(2, 20, 16).repeat(3, 1)
    d, w = render_depth(torch.zeros(3, 16), t)
    assert torch.equal(d, torch.zeros(3)) and torch.equal(w, torch.zeros(3, 16))
    # With delta_N = 1e10 a tiny density on the last sample only makes it opaque.
    density = torch.zeros(3, 16)
    density[:, -1] = 1e-6
    d, w = render_depth(density, t, intervals="next")
    torch.testing.assert_close(d, torch.full((3,), 20.0))


def test_far_values_keep_precision():
    # Large accumulated optical depth before the last sample must not be lost to the 1e10 term.
    t = torch.tensor([[1.0, 2.0, 3.0]])
    density = torch.tensor([[1.0, 1.0, 0.3]])
    _, w = render_depth(density, t, intervals="next")
    torch.testing.assert_close(w[0, 2], torch.tensor(math.exp(-2.0)), rtol=1e-5, atol=0)


def test_gradient_flows_to_density():
    t = torch.linspace(1, 10, 8).repeat(2, 1)
    density = torch.full((2, 8), 0.3, requires_grad=True)
    for intervals in ("previous", "next"):
        density.grad = None
        d, _ = render_depth(density, t, intervals=intervals)
        d.sum().backward()
        assert density.grad is not None and torch.isfinite(density.grad).all()
        assert (density.grad[:, :-1].abs() > 0).all()


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="density"):
        render_depth(torch.zeros(4), torch.zeros(4))
    with pytest.raises(ValueError, match="t must match"):
        render_depth(torch.zeros(2, 3), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="z must match"):
        render_depth(torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(3, 2))


def test_density_to_occupancy():
    occ = density_to_occupancy(torch.tensor([0.0, math.log(2) / 0.5]), 0.5)
    torch.testing.assert_close(occ, torch.tensor([0.0, 0.5]))


def test_strata_renders_with_the_given_delta():
    g = torch.Generator().manual_seed(1)
    density = torch.rand(5, 6, generator=g, dtype=torch.float64)
    t = torch.sort(torch.rand(5, 6, generator=g, dtype=torch.float64) * 20 + 1, dim=1).values
    delta = torch.rand(5, 6, generator=g, dtype=torch.float64) + 0.1
    d, w = render_depth(density, t, intervals="strata", delta=delta)
    for i in range(5):  # the textbook quadrature with the given lengths
        trans, depth = 1.0, 0.0
        for j in range(6):
            alpha = 1.0 - math.exp(-float(density[i, j] * delta[i, j]))
            assert float(w[i, j]) == pytest.approx(trans * alpha, abs=1e-12)
            depth += trans * alpha * float(t[i, j])
            trans *= 1.0 - alpha
        assert float(d[i]) == pytest.approx(depth, abs=1e-10)
    # uniform strata of the sample spacing: "previous" but for the first sample's stretch from the origin
    t_u = torch.linspace(1.5, 6.5, 6, dtype=torch.float64).repeat(5, 1)
    d_s, _ = render_depth(density, t_u, intervals="strata", delta=torch.ones_like(t_u))
    dens_p = density.clone()
    dens_p[:, 0] = density[:, 0] / 1.5  # previous: delta_1 = t_1 = 1.5
    d_p, _ = render_depth(dens_p, t_u, intervals="previous")
    torch.testing.assert_close(d_s, d_p)
    with pytest.raises(ValueError, match="delta"):
        render_depth(density, t, intervals="strata")
    with pytest.raises(ValueError, match="delta"):
        render_depth(density, t, intervals="strata", delta=delta[:, :3])
