"""NerfBranch ``candidates`` and the host-sync-free calibration.

- ``candidate_mask`` against a slow loop over every fine voxel;
- ``candidates="coarse"``: at the candidate voxels the occupancy of ``candidates="all"`` (same weights),
  0 elsewhere; θ_cand = 0 with a large dilation gives "all" (up to float rounding of the field's
  batched matmuls: the two evaluate different point batches; the proposed voxels are the same exactly);
- ``candidates="all"`` (every voxel in every camera) against golden values, with and without calibration;
- the calibration shift and its EMA are tensor ops (no Tensor -> Python read), against pinned values.

Golden values: tests/golden/nerf_propose_all.npz and the PRIOR_SHIFTS / CALIBRATED_OCCUPANCY /
TRACKED_FRACTIONS constants, computed by the code they test. After an intended change of the branch's
numerics (its init, field, proposal or calibration) regenerate them with
``PYTHONPATH=. python tests/nerf/test_nerf_candidates.py`` (rewrites the npz, prints the constants).
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
import torch

from hybridocc.geometry import VoxelGrid, transform_points
from hybridocc.model.nerf.branch import calibrated_occupancy, candidate_mask
from hybridocc.model.nerf.render import density_to_occupancy
from hybridocc.model.outputs import OccupancyGuide, ProposalStats
from tests.helpers.nerf import GRID, small_branch, toy_batch


pytestmark = pytest.mark.usefixtures("single_thread")  # tests/nerf/conftest.py


# ------------------------------------------------------------------------------ golden values
GOLDEN_PROPOSE = Path(__file__).resolve().parents[1] / "golden" / "nerf_propose_all.npz"
"""``propose(1, ...)`` of ``candidates="all"`` (every voxel in every camera) per case of PROPOSE_CASES."""
PROPOSE_CASES = {  # name -> (field, proposal_chunk, calibrated)
    "tiny_calibrated": ("tiny", 65536, True), "resnet_calibrated": ("resnet", 97, True),
    "tiny": ("tiny", 65536, False), "resnet": ("resnet", 97, False),
}
PRIOR_SHIFTS = [  # occ_fraction[0] (float32) -> prior_shift(0)
    ([0.06, 0.5], -2.751535336820398), ([0.3, 0.3], 0.0), ([0.0, 1.0], -18.42048073395181),
    ([float("nan"), 0.5], 0.0), ([0.2, float("inf")], 0.0),
]
CALIBRATED_DENSITY = [0.0, 0.01, 0.3, 2.0, 40.0]
CALIBRATED_OCCUPANCY = {  # shift -> calibrated_occupancy(CALIBRATED_DENSITY, voxel size 0.8, shift)
    0.0: [0.0, 0.007968085817992687, 0.213372141122818, 0.7981035113334656, 1.0],
    -2.5: [8.208499973931875e-32, 0.0006588795222342014, 0.021780529990792274, 0.24498935043811798, 1.0],
    1.25: [3.4903429018287976e-30, 0.027270227670669556, 0.4863240718841553, 0.9324207305908203, 1.0],
}
TRACKED_FRACTIONS = [  # occ_fraction[1] after each _track_fractions step of _fraction_steps()
    [0.8395400047302246, 0.5249999761581421], [0.8393254280090332, 0.5252499580383301],
    [0.8394583463668823, 0.5249974727630615], [0.8394604921340942, 0.5237475037574768],
]


def _propose_case(name: str):
    """The eval branch (seed 0) and toy batch (seed 4) of a PROPOSE_CASES case; calibrated: fractions
    [0.07, 0.45] at level 1 (a shift != 0)."""
    field, chunk, calibrated = PROPOSE_CASES[name]
    batch = toy_batch(4)
    torch.manual_seed(0)
    branch = small_branch("uniform", field=field, proposal_chunk=chunk, calibrate=calibrated).eval()
    if calibrated:
        branch.occ_fraction[1] = torch.tensor([0.07, 0.45])
    return branch, batch


def _fraction_steps():
    """4 seeded (labels, BCE targets) pairs for ``_track_fractions`` at level 1."""
    g = torch.Generator().manual_seed(0)
    for _ in range(4):
        labels = torch.randint(0, 6, (2, *GRID.shape), generator=g)
        labels[torch.rand(2, *GRID.shape, generator=g) < 0.1] = 255
        yield labels, (torch.rand(40, generator=g) < 0.5).float()


def write_golden() -> None:
    """Rewrite GOLDEN_PROPOSE from the current code and print the pinned values (to paste above)."""
    torch.set_num_threads(1)
    arrays = {}
    for name in PROPOSE_CASES:
        branch, batch = _propose_case(name)
        arrays[name] = branch.propose(1, batch["feats"], batch["views"], GRID).numpy()
    GOLDEN_PROPOSE.parent.mkdir(exist_ok=True)
    np.savez_compressed(GOLDEN_PROPOSE, **arrays)
    branch = small_branch("uniform")
    for fr, _ in PRIOR_SHIFTS:
        branch.occ_fraction[0] = torch.tensor(fr)
        print("prior_shift", fr, repr(float(branch.prior_shift(0))))
    for shift in CALIBRATED_OCCUPANCY:
        occ = calibrated_occupancy(torch.tensor(CALIBRATED_DENSITY), 0.8, torch.tensor(shift, dtype=torch.float64))
        print("calibrated_occupancy", shift, occ.tolist())
    branch = small_branch("uniform").train()
    for labels, target in _fraction_steps():
        branch._track_fractions(1, labels, target)
        print("occ_fraction[1]", branch.occ_fraction[1].tolist())


# ------------------------------------------------------------------------------ candidate mask
def loop_candidate_mask(probability, fine_shape, threshold, dilation):
    """Slow: a fine voxel is a candidate iff some fine voxel within Chebyshev distance ``dilation`` (inside
    the grid) has a parent with probability >= threshold."""
    b = probability.shape[0]
    fx, fy, fz = fine_shape
    f = fx // probability.shape[1]
    out = torch.zeros(b, fx, fy, fz, dtype=torch.bool)
    for bi, x, y, z in itertools.product(range(b), range(fx), range(fy), range(fz)):
        for dx, dy, dz in itertools.product(range(-dilation, dilation + 1), repeat=3):
            u, v, w = x + dx, y + dy, z + dz
            if 0 <= u < fx and 0 <= v < fy and 0 <= w < fz and probability[bi, u // f, v // f, w // f] >= threshold:
                out[bi, x, y, z] = True
                break
    return out


@pytest.mark.parametrize("threshold,dilation", [(0.1, 0), (0.1, 1), (0.5, 2), (0.0, 0), (0.95, 1)])
def test_candidate_mask_matches_a_loop(threshold, dilation):
    g = torch.Generator().manual_seed(1)
    fine = VoxelGrid((-4.0, -4.0, -1.0), (4.0, 4.0, 1.0), (8, 6, 4))
    coarse = fine.coarser(2)
    prob = torch.rand(2, *coarse.shape, generator=g) ** 3  # mostly low, a few high
    got = candidate_mask(prob, coarse, fine, threshold, dilation)
    want = loop_candidate_mask(prob, fine.shape, threshold, dilation)
    assert got.dtype == torch.bool and got.shape == (2, *fine.shape)
    assert torch.equal(got, want)
    if threshold == 0.0:
        assert got.all()


def test_candidate_mask_errors():
    coarse = GRID.coarser(2)
    prob = torch.rand(1, *coarse.shape)
    with pytest.raises(ValueError, match="probability must be"):
        candidate_mask(prob[..., :1], coarse, GRID, 0.1, 1)
    with pytest.raises(ValueError, match="probability must be"):
        candidate_mask(prob > 0.5, coarse, GRID, 0.1, 1)
    with pytest.raises(ValueError, match="integer multiple"):
        candidate_mask(torch.rand(1, 3, 3, 3), VoxelGrid((0.0,) * 3, (3.0,) * 3, (3, 3, 3)), GRID, 0.1, 1)
    with pytest.raises(ValueError, match="threshold"):
        candidate_mask(prob, coarse, GRID, 1.5, 1)
    with pytest.raises(ValueError, match="candidates must be"):
        small_branch("uniform", candidates="near")
    with pytest.raises(ValueError, match="candidate_threshold"):
        small_branch("uniform", candidate_threshold=-0.1)
    with pytest.raises(ValueError, match="candidate_dilation"):
        small_branch("uniform", candidate_dilation=-1)


def test_occupancy_guide_validates_its_fields():
    coarse = GRID.coarser(2)
    occ = torch.zeros(2, *coarse.shape, dtype=torch.bool)
    OccupancyGuide(occ, coarse, torch.zeros(2, *coarse.shape))
    with pytest.raises(ValueError, match="OccupancyGuide.occupied"):
        OccupancyGuide(occ.float(), coarse)
    with pytest.raises(ValueError, match="OccupancyGuide.occupied"):
        OccupancyGuide(occ[..., :1], coarse)
    with pytest.raises(ValueError, match="OccupancyGuide.probability"):
        OccupancyGuide(occ, coarse, torch.zeros(1, *coarse.shape))
    with pytest.raises(ValueError, match="OccupancyGuide.probability"):
        OccupancyGuide(occ, coarse, occ)


# ------------------------------------------------------------------------------ coarse vs all
def _calibrated_branch(field: str, **kw):
    torch.manual_seed(0)
    branch = small_branch("uniform", field=field, **kw).eval()
    branch.occ_fraction[0] = torch.tensor([0.06, 0.5])  # a real shift, so the calibrated form is exercised
    return branch


def _guide(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    coarse = GRID.coarser(2)
    prob = torch.rand(2, *coarse.shape, generator=g) ** 2
    return OccupancyGuide(prob >= 0.5, coarse, prob)


@pytest.mark.parametrize("field,chunk,far", [("tiny", 65536, 12.0), ("resnet", 97, 12.0), ("tiny", 131, 4.0)])
def test_coarse_equals_all_at_candidates_and_is_zero_elsewhere(field, chunk, far):
    batch, guide = toy_batch(), _guide()
    branch = _calibrated_branch(field, proposal_chunk=chunk, far=far)  # far 4: half the grid is beyond it
    full = branch.propose(0, batch["feats"], batch["views"], GRID, guide=guide)  # "all" ignores the guide
    assert torch.equal(full, branch.propose(0, batch["feats"], batch["views"], GRID))
    branch.candidates, branch.candidate_threshold, branch.candidate_dilation = "coarse", 0.3, 1
    sparse = branch.propose(0, batch["feats"], batch["views"], GRID, guide=guide)
    mask = loop_candidate_mask(guide.probability, GRID.shape, 0.3, 1)
    assert 0.1 < mask.float().mean() < 0.9 and (full[mask] > 0).any() and (full[~mask] > 0).any()  # not trivial
    torch.testing.assert_close(sparse[mask], full[mask], rtol=0, atol=1e-6)
    assert torch.equal(sparse[mask] > 0, full[mask] > 0)
    assert (sparse[~mask] == 0).all()


def test_coarse_with_zero_threshold_and_a_large_dilation_is_all():
    batch, guide = toy_batch(2), _guide(1)
    branch = _calibrated_branch("tiny", proposal_chunk=113)
    full = branch.propose(0, batch["feats"], batch["views"], GRID, guide=guide)
    branch.candidates, branch.candidate_threshold, branch.candidate_dilation = "coarse", 0.0, 50
    sparse = branch.propose(0, batch["feats"], batch["views"], GRID, guide=guide)
    torch.testing.assert_close(sparse, full, rtol=0, atol=1e-6)
    assert torch.equal(sparse > 0, full > 0) and (full > 0).any()
    # only a large dilation (θ_cand near 1: a single candidate parent) reaches every voxel as well
    one = torch.zeros_like(guide.probability)
    one[:, 0, 0, 0] = 1.0
    branch.candidate_threshold = 1.0
    far_reach = branch.propose(0, batch["feats"], batch["views"], GRID, guide=OccupancyGuide(one >= 0.5, guide.grid, one))
    torch.testing.assert_close(far_reach, full, rtol=0, atol=1e-6)
    # no guide (the first level of the branch-only path): every voxel
    torch.testing.assert_close(branch.propose(0, batch["feats"], batch["views"], GRID), full, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="guide.probability|OccupancyGuide.probability"):
        branch.propose(0, batch["feats"], batch["views"], GRID, guide=OccupancyGuide(guide.occupied, guide.grid))
    with pytest.raises(ValueError, match="samples like feats"):
        half = OccupancyGuide(guide.occupied[:1], guide.grid, guide.probability[:1])
        branch.propose(0, batch["feats"], batch["views"], GRID, guide=half)


def test_forward_passes_the_guide_to_the_proposal():
    batch, guide = toy_batch(), _guide()
    branch = _calibrated_branch("tiny", levels=2, level_ids=(1, 2), candidates="coarse", candidate_threshold=0.3,
                                candidate_dilation=0)
    out = branch(1, batch["feats"], batch["views"], GRID, guide, None)
    mask = loop_candidate_mask(guide.probability, GRID.shape, 0.3, 0)
    assert (out.occupancy[~mask] == 0).all() and (out.occupancy[mask] > 0).any()


# ------------------------------------------------------------------------------ "all": golden values
@pytest.mark.parametrize("name", list(PROPOSE_CASES))
def test_all_matches_the_golden_proposal(name):
    branch, batch = _propose_case(name)
    if PROPOSE_CASES[name][2]:
        assert float(branch.prior_shift(1)) != 0.0
    got = branch.propose(1, batch["feats"], batch["views"], GRID)
    golden = np.load(GOLDEN_PROPOSE)
    torch.testing.assert_close(got, torch.from_numpy(golden[name]), rtol=1e-5, atol=1e-6)
    assert (got > 0).any()
    if PROPOSE_CASES[name][2]:  # fractions not known yet (NaN): no shift, the uncalibrated branch's occupancy
        branch.occ_fraction.fill_(float("nan"))
        plain = name.removesuffix("_calibrated")
        torch.testing.assert_close(branch.propose(1, batch["feats"], batch["views"], GRID),
                                   torch.from_numpy(golden[plain]), rtol=1e-5, atol=1e-6)


def test_prior_shift_is_a_tensor_with_the_golden_value():
    """logit(true) - logit(sampled) of the fractions clamped to [1e-4, 1 - 1e-4]; 0 when one is not finite."""
    branch = small_branch("uniform")
    for fr, want in PRIOR_SHIFTS:
        branch.occ_fraction[0] = torch.tensor(fr)
        shift = branch.prior_shift(0)
        assert isinstance(shift, torch.Tensor) and shift.ndim == 0
        assert float(shift) == pytest.approx(want, rel=1e-12, abs=1e-12)
    density = torch.tensor(CALIBRATED_DENSITY)
    for shift, want in CALIBRATED_OCCUPANCY.items():
        got = calibrated_occupancy(density, 0.8, torch.tensor(shift, dtype=torch.float64))
        torch.testing.assert_close(got, torch.tensor(want), rtol=1e-6, atol=1e-7)
    assert torch.equal(calibrated_occupancy(density, 0.8, torch.tensor(0.0, dtype=torch.float64)),
                       density_to_occupancy(density, 0.8))
    assert torch.equal(calibrated_occupancy(density, 0.8, None), density_to_occupancy(density, 0.8))
    with pytest.raises(ValueError, match="shift"):
        calibrated_occupancy(density, 0.8, torch.zeros(2))
    off = small_branch("uniform", calibrate=False)
    assert float(off.prior_shift(0)) == 0.0


def test_track_fractions_matches_the_golden_update():
    """The first step sets the fractions (NaN before), later ones move them by PRIOR_MOMENTUM: golden values."""
    branch = small_branch("uniform").train()
    for (labels, target), want in zip(_fraction_steps(), TRACKED_FRACTIONS, strict=True):
        branch._track_fractions(1, labels, target)
        torch.testing.assert_close(branch.occ_fraction[1], torch.tensor(want), rtol=1e-6, atol=0)
        assert torch.isnan(branch.occ_fraction[0]).all()  # other levels untouched
    # nothing known (all ignore / no BCE sample): unchanged
    before = branch.occ_fraction.clone()
    branch._track_fractions(1, torch.full((1, *GRID.shape), 255), torch.ones(3))
    branch._track_fractions(1, labels, torch.zeros(0))
    assert torch.equal(torch.nan_to_num(branch.occ_fraction, 7.0), torch.nan_to_num(before, 7.0))


class _HostReads:
    """Counts Tensor -> Python reads (item, bool, int, float, index, tolist) while active."""

    NAMES = ("item", "__bool__", "__int__", "__float__", "__index__", "tolist")

    def __enter__(self):
        self.count, self.saved = 0, {}
        for name in self.NAMES:
            orig = getattr(torch.Tensor, name)
            self.saved[name] = orig

            def counted(t, *a, _orig=orig, **k):
                self.count += 1
                return _orig(t, *a, **k)

            setattr(torch.Tensor, name, counted)
        return self

    def __exit__(self, *exc):
        for name, orig in self.saved.items():
            setattr(torch.Tensor, name, orig)


def test_calibration_and_stats_read_nothing_to_the_host():
    branch = small_branch("uniform").train()
    labels = torch.randint(0, 6, (2, *GRID.shape))
    density = torch.rand(100)
    with _HostReads() as reads:
        branch._track_fractions(0, labels, torch.ones(8))
        shift = branch.prior_shift(0)
        calibrated_occupancy(density, 1.0, shift)
        stats = ProposalStats(labels.bool().sum(), (labels > 2).sum(), 5, labels.numel())
        bce = branch._select_voxels(labels, torch.Generator().manual_seed(0))
    assert reads.count == 0
    with _HostReads() as reads:  # the probe counts: reading a count converts (once)
        assert stats.explicit == int(labels.bool().sum()) and stats.implicit == int((labels > 2).sum())
    assert reads.count >= 2
    vb, vi, target = bce
    assert target.dtype == torch.float32 and target.shape == vi.shape
    flat = labels.reshape(2, -1)[vb, vi]
    assert torch.equal(target, ((flat >= 1) & (flat <= 254)).float())
    with pytest.raises(ValueError, match="ProposalStats.explicit_count"):
        ProposalStats(torch.tensor(1.5), 0, 0, 0)


# ------------------------------------------------------------------------------ skip_explicit
def _explicit(seed: int = 2) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(2, *GRID.shape, generator=g) < 0.4  # (B, X, Y, Z) bool: about 40 % of the voxels


@pytest.mark.parametrize("candidates", ["all", "coarse"])
def test_skip_explicit_leaves_out_the_explicit_voxels_and_nothing_else(candidates):
    batch, guide = toy_batch(), _guide()
    explicit = _explicit()
    with_explicit = OccupancyGuide(guide.occupied, guide.grid, guide.probability, explicit)
    branch = _calibrated_branch("resnet", proposal_chunk=89, candidates=candidates, candidate_threshold=0.3)
    plain = branch.propose(0, batch["feats"], batch["views"], GRID, guide=with_explicit)  # skip_explicit off
    branch.skip_explicit = True
    skipped = branch.propose(0, batch["feats"], batch["views"], GRID, guide=with_explicit)
    assert (plain[explicit] > 0).any() and (plain[~explicit] > 0).any()  # not trivial
    assert (skipped[explicit] == 0).all()
    torch.testing.assert_close(skipped[~explicit], plain[~explicit], rtol=0, atol=1e-6)
    assert torch.equal(skipped[~explicit] >= 0.5, plain[~explicit] >= 0.5)
    # a guide without an explicit set (the no-Transformer ablation): nothing is skipped
    torch.testing.assert_close(branch.propose(0, batch["feats"], batch["views"], GRID, guide=guide), plain,
                               rtol=0, atol=1e-6)


def test_skip_explicit_refuses_an_explicit_set_on_another_grid():
    batch, guide = toy_batch(), _guide()
    branch = _calibrated_branch("tiny", skip_explicit=True)
    coarse_sized = OccupancyGuide(guide.occupied, guide.grid, guide.probability, guide.occupied)  # the coarse shape
    with pytest.raises(ValueError, match="guide.explicit must be"):
        branch.propose(0, batch["feats"], batch["views"], GRID, guide=coarse_sized)
    with pytest.raises(ValueError, match="OccupancyGuide.explicit"):
        OccupancyGuide(guide.occupied, guide.grid, guide.probability, _explicit().float())
    with pytest.raises(ValueError, match="OccupancyGuide.explicit"):
        OccupancyGuide(guide.occupied, guide.grid, guide.probability, _explicit()[:1])


# ------------------------------------------------------------------------------ proposal_views
def test_proposal_pairs_keeps_image_pairs_and_margins_only_where_no_image_sees():
    from hybridocc.model.nerf.branch import proposal_pairs

    # 3 cameras x 5 voxels
    inside = torch.tensor([[1, 1, 0, 1, 0], [1, 1, 1, 0, 0], [0, 1, 1, 0, 0]], dtype=torch.bool)
    in_image = torch.tensor([[1, 0, 0, 0, 1], [0, 0, 1, 0, 0], [0, 1, 0, 0, 0]], dtype=torch.bool)
    expected = torch.tensor([
        [1, 0, 0, 1, 0],  # v0: image of cam 0 only; v3: seen by no image, cam 0's margin holds it
        [0, 0, 1, 0, 0],  # v2: image of cam 1 (cam 2 only by margin)
        [0, 1, 0, 0, 0],  # v1: image of cam 2; v4: in_image but outside the extended view: never
    ], dtype=torch.bool)
    assert torch.equal(proposal_pairs(inside, in_image), expected)


def _overlapping_batch():
    """toy_batch with the second camera turned to 50 deg: the cameras' margins reach into each other's image."""
    from tests.helpers.nerf import looking_along, views_of

    data = toy_batch(0)
    v = data["views"]
    g2c = v.grid2cam.clone()
    g2c[:, 1] = looking_along(50.0)
    data["views"] = views_of(v.cam2img, g2c)
    return data


def _per_camera_occupancy(branch, data, level_idx, grid):
    """Slow reference: each camera's calibrated occupancy at every voxel (B, N, V), -1 where the camera's
    extended view does not hold the voxel, and the image visibility (B, N, V)."""
    from hybridocc.geometry import project_points
    from hybridocc.model.nerf.branch import _voxel_size

    feats, views = data["feats"], data["views"]
    b, n = feats.shape[:2]
    sphere = branch.build_sphere(feats, views, level_idx)
    field = branch.field_for(level_idx)
    centres = grid.index_to_point(grid.all_indices())  # (V, 3)
    occ = torch.full((b, n, grid.num_voxels), -1.0)
    for bi, ci in itertools.product(range(b), range(n)):
        p_cam = transform_points(centres, views.grid2cam[bi, ci])  # (V, 3)
        cam = torch.full((centres.shape[0],), bi * n + ci)
        _, inside = sphere.to_unit_flat(cam, p_cam)
        inside &= p_cam[:, 2] <= branch.far
        sigma = branch._evaluate(field, sphere, cam[inside], p_cam[inside])
        occ[bi, ci, inside] = calibrated_occupancy(sigma, _voxel_size(grid), branch.prior_shift(level_idx)).float()
    _, _, visible = project_points(centres.unsqueeze(0).expand(b, -1, -1), views.grid2img, views.image_hw)
    return occ, visible


@pytest.mark.parametrize("candidates", ["all", "coarse"])
def test_propose_image_first_is_the_max_over_the_kept_cameras(candidates):
    data = _overlapping_batch()
    torch.manual_seed(0)
    branch = small_branch("uniform", proposal_views="image_first", candidates=candidates, candidate_threshold=0.0,
                          candidate_dilation=0).eval()
    with torch.no_grad():
        got = branch.propose(0, data["feats"], data["views"], GRID, guide=None)
        occ, visible = _per_camera_occupancy(branch, data, 0, GRID)
        branch.proposal_views = "all"
        every = branch.propose(0, data["feats"], data["views"], GRID, guide=None)
    inside = occ >= 0
    seen = inside & visible
    keep = seen | (inside & ~seen.any(1, keepdim=True))
    expected = torch.where(keep, occ, torch.zeros_like(occ)).amax(1).reshape(got.shape)  # max over kept cameras
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(every, torch.where(inside, occ, torch.zeros_like(occ)).amax(1).reshape(got.shape),
                               rtol=1e-5, atol=1e-6)
    # the rig overlaps: some voxels lose a margin evaluation, and those differ between the two modes
    assert int(keep.sum()) < int(inside.sum())
    assert (got <= every + 1e-6).all()  # a max over a subset of the cameras
    assert ((got > 0) == (every > 0)).all()  # every voxel some camera holds is still evaluated


def test_proposal_views_is_validated():
    with pytest.raises(ValueError, match="proposal_views"):
        small_branch("uniform", proposal_views="images")


if __name__ == "__main__":
    write_golden()
