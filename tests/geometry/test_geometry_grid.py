"""VoxelGrid: facts about the three dataset grids, index <-> metre arithmetic and the coarse/fine pyramid.

Expected values are hand-computed from the dataset definitions (DESIGN.md §2, anchors §1.11, §2.1, §5.1),
not taken from the code under test.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from hybridocc.geometry import NUSCENES_GRID, OCC3D_GRID, SEMANTICKITTI_GRID, VoxelGrid

# ------------------------------------------------------------------------------ the dataset grids


@pytest.mark.parametrize(
    "grid, size, shape, samples",
    [
        # SurroundOcc-nuScenes: [-50,-50,-5, 50,50,3], 0.5 m. centre = lo + (i + 0.5) * 0.5
        (NUSCENES_GRID, 0.5, (200, 200, 16), [
            ((0, 0, 0), (-49.75, -49.75, -4.75)),
            ((199, 199, 15), (49.75, 49.75, 2.75)),
            ((100, 37, 8), (0.25, -31.25, -0.75)),
        ]),
        # Occ3D: [-40,-40,-1, 40,40,5.4], 0.4 m.
        (OCC3D_GRID, 0.4, (200, 200, 16), [
            ((0, 0, 0), (-39.8, -39.8, -0.8)),
            ((199, 199, 15), (39.8, 39.8, 5.2)),
            ((100, 50, 3), (0.2, -19.8, 0.4)),
        ]),
        # SemanticKITTI: origin (0, -25.6, -2), 0.2 m, 256 x 256 x 32.
        (SEMANTICKITTI_GRID, 0.2, (256, 256, 32), [
            ((0, 0, 0), (0.1, -25.5, -1.9)),
            ((255, 255, 31), (51.1, 25.5, 4.3)),
            ((128, 128, 10), (25.7, 0.1, 0.1)),
        ]),
    ],
    ids=["nuscenes", "occ3d", "semantickitti"],
)
def test_dataset_grid_centres_hand_computed(grid: VoxelGrid, size: float, shape, samples) -> None:
    assert grid.shape == shape
    np.testing.assert_allclose(grid.voxel_size, (size,) * 3, rtol=0, atol=1e-12)
    assert grid.num_voxels == shape[0] * shape[1] * shape[2]
    index = torch.tensor([s[0] for s in samples])
    expected = np.array([s[1] for s in samples])
    np.testing.assert_allclose(grid.index_to_point(index, torch.float64).numpy(), expected, atol=1e-9)
    np.testing.assert_allclose(grid.index_to_point(index).numpy(), expected, atol=1e-5)  # float32 default
    # and every centre maps back to its own voxel
    back, inside = grid.point_to_index(torch.from_numpy(expected))
    assert inside.all()
    assert torch.equal(back, index)


def test_centres_formula_on_every_voxel_of_a_small_grid() -> None:
    grid = VoxelGrid((-1.0, 2.0, -0.5), (2.0, 4.0, 0.5), (3, 4, 5))
    lo, s = np.array(grid.lo), np.array([1.0, 0.5, 0.2])
    for x, y, z in itertools.product(range(3), range(4), range(5)):
        want = lo + (np.array([x, y, z]) + 0.5) * s
        got = grid.centers_numpy()[x, y, z]
        np.testing.assert_allclose(got, want, atol=1e-12)
    # all_centers is the same set, in flat C order of [x, y, z]
    np.testing.assert_allclose(grid.all_centers(dtype=torch.float64).numpy(), grid.centers_numpy().reshape(-1, 3))


def test_from_range_equals_explicit_construction() -> None:
    g = VoxelGrid.from_range([-50, -50, -5, 50, 50, 3], (200, 200, 16))
    assert g == NUSCENES_GRID
    assert g.to_dict() == {"lo": [-50.0, -50.0, -5.0], "hi": [50.0, 50.0, 3.0], "shape": [200, 200, 16]}


# ------------------------------------------------------------------------------- point -> index


def test_point_to_index_is_floor_for_random_points() -> None:
    gen = torch.Generator().manual_seed(0)
    lo, hi = torch.tensor(NUSCENES_GRID.lo, dtype=torch.float64), torch.tensor(NUSCENES_GRID.hi, dtype=torch.float64)
    pts = lo + torch.rand(2000, 3, generator=gen, dtype=torch.float64) * (hi - lo)
    idx, inside = NUSCENES_GRID.point_to_index(pts)
    assert inside.all()
    want = np.floor((pts.numpy() - np.array([-50.0, -50.0, -5.0])) / 0.5).astype(np.int64)
    np.testing.assert_array_equal(idx.numpy(), want)
    # the centre of the voxel found is within half a voxel of the point on each axis
    centre = NUSCENES_GRID.index_to_point(idx, torch.float64)
    assert float((centre - pts).abs().max()) <= 0.25 + 1e-9


def test_point_to_index_bounds_lower_inclusive_upper_exclusive() -> None:
    g = NUSCENES_GRID
    pts = torch.tensor(
        [
            [-50.0, -50.0, -5.0],  # lo: inside, voxel 0
            [49.999, 49.999, 2.999],  # just below hi: inside, last voxel
            [50.0, 0.0, 0.0],  # x at hi: outside
            [0.0, 50.0, 0.0],  # y at hi: outside
            [0.0, 0.0, 3.0],  # z at hi: outside
            [-50.001, 0.0, 0.0],  # just below lo: outside
            [-48.5, 0.0, 0.0],  # an interior voxel face belongs to the upper voxel: 1.5 / 0.5 = 3
        ],
        dtype=torch.float64,
    )
    idx, inside = g.point_to_index(pts)
    assert inside.tolist() == [True, True, False, False, False, False, True]
    assert idx[0].tolist() == [0, 0, 0]
    assert idx[1].tolist() == [199, 199, 15]
    assert idx[6, 0].item() == 3
    # outside points still get an index inside the grid (callers mask with `inside`)
    assert ((idx >= 0) & (idx < torch.tensor(g.shape))).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_point_to_index_non_finite_points_are_outside(dtype) -> None:
    nan, inf = float("nan"), float("inf")
    pts = torch.tensor(
        [[nan, 0.0, 0.0], [0.0, nan, 0.0], [0.0, 0.0, nan], [inf, 0.0, 0.0], [-inf, 0.0, 0.0], [1e30, 0.0, 0.0],
         [0.1, 0.1, 0.1]],
        dtype=dtype,
    )
    idx, inside = NUSCENES_GRID.point_to_index(pts)
    assert inside.tolist() == [False] * 6 + [True]
    assert ((idx >= 0) & (idx < torch.tensor(NUSCENES_GRID.shape))).all()
    assert idx[-1].tolist() == [100, 100, 10]


def test_point_to_index_keeps_leading_dims() -> None:
    pts = torch.zeros(2, 3, 5, 3)
    idx, inside = OCC3D_GRID.point_to_index(pts)
    assert idx.shape == (2, 3, 5, 3) and inside.shape == (2, 3, 5)
    assert idx.dtype == torch.long and inside.dtype == torch.bool
    # (0, 0, 0) in the Occ3D grid: x, y = 40 / 0.4 = 100, z = 1 / 0.4 = 2.5 -> 2
    assert idx[0, 0, 0].tolist() == [100, 100, 2]


# ---------------------------------------------------------------------------------- flat index


@pytest.mark.parametrize("grid", [NUSCENES_GRID, SEMANTICKITTI_GRID, VoxelGrid((0, 0, 0), (1, 1, 1), (3, 5, 7))])
def test_flatten_matches_numpy_ravel_multi_index(grid: VoxelGrid) -> None:
    gen = torch.Generator().manual_seed(1)
    idx = torch.stack([torch.randint(0, n, (500,), generator=gen) for n in grid.shape], dim=-1)
    flat = grid.flatten(idx)
    want = np.ravel_multi_index(tuple(idx.numpy().T), grid.shape)  # C order over (X, Y, Z)
    np.testing.assert_array_equal(flat.numpy(), want)
    assert torch.equal(grid.unflatten(flat), idx)
    np.testing.assert_array_equal(np.stack(np.unravel_index(want, grid.shape), -1), grid.unflatten(flat).numpy())


def test_flat_order_equals_dense_array_reshape() -> None:
    """A dense [x, y, z] array reshaped to 1-D holds voxel (x, y, z) at flatten((x, y, z))."""
    grid = VoxelGrid((0, 0, 0), (1, 1, 1), (4, 3, 2))
    dense = torch.arange(24).reshape(4, 3, 2) * 10
    all_idx = grid.all_indices()
    assert all_idx.shape == (24, 3)
    assert torch.equal(grid.flatten(all_idx), torch.arange(24))
    assert torch.equal(dense[all_idx[:, 0], all_idx[:, 1], all_idx[:, 2]], dense.reshape(-1))
    np.testing.assert_array_equal(all_idx.numpy(), np.indices((4, 3, 2)).reshape(3, -1).T)


# ------------------------------------------------------------------------------- coarse <-> fine


def test_pyramid_shapes_nuscenes_and_semantickitti() -> None:
    levels = NUSCENES_GRID.pyramid(4)
    assert [g.shape for g in levels] == [(25, 25, 2), (50, 50, 4), (100, 100, 8), (200, 200, 16)]
    assert [g.voxel_size for g in levels] == [(4.0,) * 3, (2.0,) * 3, (1.0,) * 3, (0.5,) * 3]
    assert all(g.lo == NUSCENES_GRID.lo and g.hi == NUSCENES_GRID.hi for g in levels)
    assert levels[-1] == NUSCENES_GRID
    levels = SEMANTICKITTI_GRID.pyramid(4)
    assert [g.shape for g in levels] == [(32, 32, 4), (64, 64, 8), (128, 128, 16), (256, 256, 32)]
    np.testing.assert_allclose([g.voxel_size[0] for g in levels], [1.6, 0.8, 0.4, 0.2], atol=1e-12)
    assert NUSCENES_GRID.pyramid(1) == [NUSCENES_GRID]
    with pytest.raises(ValueError, match="divisible"):
        NUSCENES_GRID.pyramid(5)  # 25 x 25 x 2 cannot be halved again
    assert NUSCENES_GRID.coarser(8).finer(8) == NUSCENES_GRID


def test_parent_child_relations_are_consistent_with_coarser() -> None:
    fine = NUSCENES_GRID
    coarse = fine.coarser(2)
    gen = torch.Generator().manual_seed(2)
    idx = torch.stack([torch.randint(0, n, (300,), generator=gen) for n in fine.shape], dim=-1)
    parent = VoxelGrid.parent_index(idx)
    np.testing.assert_array_equal(parent.numpy(), idx.numpy() // 2)
    # the fine voxel's centre lies inside its parent's metric box (coarse grid arithmetic)
    p_idx, inside = coarse.point_to_index(fine.index_to_point(idx, torch.float64))
    assert inside.all() and torch.equal(p_idx, parent)
    # the children of the parent contain the voxel, exactly once
    children = VoxelGrid.child_indices(parent)  # (300, 8, 3)
    assert children.shape == (300, 8, 3)
    hits = (children == idx.unsqueeze(1)).all(-1).sum(-1)
    assert (hits == 1).all()


@pytest.mark.parametrize("factor", [2, 4])
def test_children_are_distinct_cover_the_parent_and_map_back(factor: int) -> None:
    coarse_idx = torch.tensor([[0, 0, 0], [3, 1, 2], [5, 5, 1]])
    ch = VoxelGrid.child_indices(coarse_idx, factor)
    assert ch.shape == (3, factor**3, 3)
    for c, kids in zip(coarse_idx.tolist(), ch.tolist()):
        want = {(c[0] * factor + a, c[1] * factor + b, c[2] * factor + d)
                for a in range(factor) for b in range(factor) for d in range(factor)}
        assert set(map(tuple, kids)) == want and len(kids) == factor**3
    assert torch.equal(VoxelGrid.parent_index(ch, factor), coarse_idx.unsqueeze(1).expand_as(ch))
    # documented order: child k has offset unravel_index(k, (f, f, f)) (C order, z fastest)
    offsets = np.stack(np.unravel_index(np.arange(factor**3), (factor,) * 3), -1)
    np.testing.assert_array_equal((ch - coarse_idx.unsqueeze(1) * factor).numpy(), np.broadcast_to(offsets, ch.shape))
    # metric: the children's centres average to the parent's centre
    fine = NUSCENES_GRID
    coarse = fine.coarser(factor)
    np.testing.assert_allclose(
        fine.index_to_point(ch, torch.float64).mean(1).numpy(), coarse.index_to_point(coarse_idx, torch.float64).numpy(),
        atol=1e-9,
    )


def test_upsample_mask_matches_a_loop_and_child_indices() -> None:
    gen = torch.Generator().manual_seed(3)
    coarse = torch.rand(2, 3, 4, 2, generator=gen) > 0.6
    fine_grid = VoxelGrid((0, 0, 0), (6, 8, 4), (6, 8, 4))
    up = fine_grid.upsample_mask(coarse)
    assert up.shape == (2, 6, 8, 4) and up.dtype == torch.bool
    for b, x, y, z in itertools.product(range(2), range(6), range(8), range(4)):
        assert up[b, x, y, z] == coarse[b, x // 2, y // 2, z // 2]
    # same set as the children of the occupied coarse voxels
    occ = coarse.nonzero()
    kids = VoxelGrid.child_indices(occ[:, 1:]).reshape(-1, 3)
    kid_b = occ[:, 0].repeat_interleave(8)
    want = torch.zeros_like(up)
    want[kid_b, kids[:, 0], kids[:, 1], kids[:, 2]] = True
    assert torch.equal(up, want)
    # float scores are repeated, not interpolated; factor 4 works on a grid divisible by 4
    scores = torch.arange(8.0).reshape(2, 2, 2)
    up4 = VoxelGrid((0, 0, 0), (1, 1, 1), (8, 8, 8)).upsample_mask(scores, 4)
    assert up4.shape == (8, 8, 8) and up4[7, 0, 5].item() == scores[1, 0, 1].item()


# ------------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    "lo, hi, shape, match",
    [
        ((0, 0, 0), (1, 1, 1), (0, 1, 1), "positive"),
        ((0, 0, 0), (1, 0, 1), (1, 1, 1), "hi > lo"),
        ((0, 0), (1, 1), (1, 1), "3 values"),
        ((0, 0, 0), (1, 1, 1), (1, 1), "3 values"),
    ],
)
def test_bad_grid_definitions(lo, hi, shape, match) -> None:
    with pytest.raises(ValueError, match=match):
        VoxelGrid(lo, hi, shape)


def test_bad_shapes_and_factors_raise_value_errors() -> None:
    g = NUSCENES_GRID
    with pytest.raises(ValueError, match="6 values"):
        VoxelGrid.from_range([0, 0, 0, 1, 1], (1, 1, 1))
    with pytest.raises(ValueError, match="divisible"):
        VoxelGrid((0, 0, 0), (1, 1, 1), (3, 4, 4)).coarser(2)
    for bad in (0, -2, 1.5):
        with pytest.raises(ValueError, match="factor"):
            g.coarser(bad)
    with pytest.raises(ValueError, match=r"points must be \(\.\.\., 3\)"):
        g.point_to_index(torch.zeros(4, 2))
    with pytest.raises(ValueError, match=r"index must be \(\.\.\., 3\)"):
        g.flatten(torch.zeros(4, 2, dtype=torch.long))
    with pytest.raises(ValueError, match=r"index must be \(\.\.\., 3\)"):
        g.index_to_point(torch.zeros(4, 4, dtype=torch.long))
    with pytest.raises(ValueError, match=r"index must be \(\.\.\., 3\)"):
        VoxelGrid.child_indices(torch.zeros(2, dtype=torch.long))
    with pytest.raises(ValueError, match=r"upsample_mask: mask must be \(\.\.\., 100, 100, 8\)"):
        g.upsample_mask(torch.zeros(1, 50, 50, 4, dtype=torch.bool))  # a level too coarse
    with pytest.raises(ValueError, match="upsample_mask"):
        g.upsample_mask(torch.zeros(100, 100, dtype=torch.bool))
    with pytest.raises(Exception):  # frozen dataclass
        g.shape = (1, 1, 1)  # type: ignore[misc]
