"""SubMConv3d: both backends (the torch one with each of its algorithms, gather_gemm and rulebook) vs
dense F.conv3d at the active sites, vs each other, edge cases."""

from __future__ import annotations

import itertools

import pytest
import torch
import torch.nn.functional as F

from hybridocc.ops import SparseVoxels, SubMConv3d, build_subm_rulebook, sparse_conv_backend_available
from hybridocc.ops import sparse_conv as sc
from hybridocc.ops.sparse_conv import spconv_importable, subm_conv3d_torch

HAS_SPCONV = spconv_importable()
needs_spconv = pytest.mark.skipif(not HAS_SPCONV, reason="spconv not importable")
# "torch:<algorithm>": the torch backend with sc.TORCH_ALGORITHM forced (the small random cases here are
# below auto's fill threshold, so auto alone would test only the rulebook path)
BACKEND_PARAMS = ["torch:gather_gemm", "torch:rulebook", pytest.param("spconv", marks=needs_spconv)]
SHAPE = (5, 6, 7)


@pytest.fixture(params=BACKEND_PARAMS)
def backend(request, monkeypatch):
    """Backend name for SubMConv3d; for "torch:<algorithm>" the torch algorithm is forced meanwhile."""
    name = request.param
    if name.startswith("torch:"):
        monkeypatch.setattr(sc, "TORCH_ALGORITHM", name.split(":", 1)[1])
        return "torch"
    return name


def _random_voxels(batch=2, shape=SHAPE, channels=3, density=0.35, dtype=torch.float32, seed=0):
    """Random sites in every batch element, plus the two extreme corners of each grid."""
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(batch, *shape, generator=g) < density
    mask[:, 0, 0, 0] = True
    mask[:, -1, -1, -1] = True
    dense = torch.randn(batch, channels, *shape, generator=g, dtype=dtype) * mask[:, None]
    return SparseVoxels.from_dense(dense, mask), dense, mask


def _dense_reference(dense, mask, weight, bias=None):
    """F.conv3d(padding=k//2) of the zero-filled dense grid, read at the active sites (input order)."""
    w = weight.permute(0, 4, 1, 2, 3)  # (out, kx, ky, kz, in) -> (out, in, kx, ky, kz)
    pad = tuple(k // 2 for k in weight.shape[1:4])
    out = F.conv3d(dense, w, bias=bias, padding=pad)
    return out.permute(0, 2, 3, 4, 1)[mask]


def _conv(backend, in_ch=3, out_ch=4, k=3, bias=False, seed=1, dtype=torch.float32):
    torch.manual_seed(seed)
    return SubMConv3d(in_ch, out_ch, k, bias=bias, backend=backend).to(dtype)


# ----------------------------------------------------------------------------- vs dense conv
@pytest.mark.parametrize("k", [1, 3, 5, (3, 1, 5)])
def test_forward_matches_dense_conv3d(backend, k):
    voxels, dense, mask = _random_voxels()
    conv = _conv(backend, k=k, bias=True)
    out = conv(voxels)
    ref = _dense_reference(dense, mask, conv.weight, conv.bias)
    assert out.features.shape == (int(mask.sum()), 4)
    assert torch.equal(out.indices, voxels.indices) and out.spatial_shape == SHAPE and out.batch_size == 2
    torch.testing.assert_close(out.features, ref, rtol=0, atol=1e-5)
    assert conv.resolved_backend(voxels) == backend


@pytest.mark.parametrize("algorithm", sc.TORCH_ALGORITHMS)
def test_torch_backend_float64_exact(algorithm, monkeypatch):
    monkeypatch.setattr(sc, "TORCH_ALGORITHM", algorithm)
    voxels, dense, mask = _random_voxels(dtype=torch.float64, seed=3)
    conv = _conv("torch", dtype=torch.float64)
    torch.testing.assert_close(conv(voxels).features, _dense_reference(dense, mask, conv.weight), rtol=0, atol=1e-12)


def test_gradients_match_dense_conv3d(backend):
    voxels, dense, mask = _random_voxels(seed=4)
    feats = voxels.features.clone().requires_grad_(True)
    conv = _conv(backend, bias=True)
    upstream = torch.randn(feats.shape[0], 4, generator=torch.Generator().manual_seed(9))
    (conv(voxels.replace_features(feats)).features * upstream).sum().backward()
    grad_w, grad_b = conv.weight.grad.clone(), conv.bias.grad.clone()

    conv.zero_grad()
    dense_in = torch.zeros_like(dense).permute(0, 2, 3, 4, 1)
    feats_d = voxels.features.clone().requires_grad_(True)
    dense_in = dense_in.index_put((mask,), feats_d).permute(0, 4, 1, 2, 3)
    (_dense_reference(dense_in, mask, conv.weight, conv.bias) * upstream).sum().backward()
    torch.testing.assert_close(feats.grad, feats_d.grad, rtol=0, atol=1e-5)
    torch.testing.assert_close(grad_w, conv.weight.grad, rtol=0, atol=1e-4)
    torch.testing.assert_close(grad_b, conv.bias.grad, rtol=0, atol=1e-4)
    assert grad_w.abs().max() > 0.1


@needs_spconv
def test_backends_agree_forward_and_backward():
    voxels, _, _ = _random_voxels(seed=5, channels=8, density=0.5)
    results = {}
    for backend in ("torch", "spconv"):
        conv = _conv(backend, in_ch=8, out_ch=6, seed=2)
        feats = voxels.features.clone().requires_grad_(True)
        out = conv(voxels.replace_features(feats)).features
        out.pow(2).sum().backward()
        results[backend] = (out.detach(), feats.grad, conv.weight.grad)
    for a, b in zip(results["torch"], results["spconv"]):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-5)


@needs_spconv
def test_state_dict_is_portable_between_backends():
    voxels, _, _ = _random_voxels(seed=6)
    src = _conv("torch", bias=True, seed=3)
    dst = _conv("spconv", bias=True, seed=4)
    dst.load_state_dict(src.state_dict())
    assert set(src.state_dict()) == {"weight", "bias"} and src.weight.shape == (4, 3, 3, 3, 3)
    torch.testing.assert_close(dst(voxels).features, src(voxels).features, rtol=0, atol=1e-5)


# ----------------------------------------------------------------------------- facts by hand
def test_isolated_sites_see_only_the_centre_tap(backend):
    # same (x, y, z) in two batch elements, and two sites whose flat keys are adjacent across a z row
    # wrap ((0, 0, Z-1) and (0, 1, 0)): none of them are neighbours.
    z = SHAPE[2]
    idx = torch.tensor([[0, 2, 2, 2], [1, 2, 2, 2], [0, 0, 0, z - 1], [0, 0, 1, 0]])
    feats = torch.randn(4, 3)
    conv = _conv(backend, bias=True)
    out = conv(SparseVoxels(feats, idx, SHAPE, 2)).features
    expected = feats @ conv.weight[:, 1, 1, 1, :].t() + conv.bias
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-6)


def test_two_neighbours_use_the_matching_taps(backend):
    # a at (1, 1, 1), b at (2, 1, 1): out[a] = W[centre] f_a + W[+x tap] f_b; out[b] uses the -x tap.
    idx = torch.tensor([[0, 1, 1, 1], [0, 2, 1, 1]])
    feats = torch.randn(2, 3)
    conv = _conv(backend)
    out = conv(SparseVoxels(feats, idx, SHAPE, 1)).features
    w = conv.weight
    exp_a = w[:, 1, 1, 1] @ feats[0] + w[:, 2, 1, 1] @ feats[1]
    exp_b = w[:, 1, 1, 1] @ feats[1] + w[:, 0, 1, 1] @ feats[0]
    torch.testing.assert_close(out, torch.stack([exp_a, exp_b]), rtol=0, atol=1e-6)


def test_empty_input(backend):
    feats = torch.zeros(0, 3, requires_grad=True)
    voxels = SparseVoxels(feats, torch.zeros(0, 4, dtype=torch.long), SHAPE, 2)
    conv = _conv(backend, bias=True)
    out = conv(voxels)
    assert out.features.shape == (0, 4) and out.num_active == 0
    out.features.sum().backward()
    assert conv.weight.grad is not None and conv.weight.grad.abs().max() == 0


def test_deterministic(backend):
    voxels, _, _ = _random_voxels(seed=7, channels=16, density=0.6)
    conv = _conv(backend, in_ch=16, out_ch=16)
    a = conv(voxels).features
    b = conv(SparseVoxels(voxels.features, voxels.indices, SHAPE, 2)).features  # fresh rulebook
    assert torch.equal(a, b)


# ----------------------------------------------------------------------------- torch rulebook
def _brute_force_pairs(indices, shape, k):
    rows = {tuple(r): i for i, r in enumerate(indices.tolist())}
    pairs = []
    for off, (i, j, l) in enumerate(itertools.product(range(k), repeat=3)):
        d = (i - k // 2, j - k // 2, l - k // 2)
        found = set()
        for out_row, (b, x, y, z) in enumerate(indices.tolist()):
            n = (b, x + d[0], y + d[1], z + d[2])
            if all(0 <= n[a + 1] < shape[a] for a in range(3)) and n in rows:
                found.add((rows[n], out_row))
        pairs.append(found)
    return pairs


@pytest.mark.parametrize("lookup", ["dense", "sorted"])
def test_rulebook_matches_brute_force(lookup):
    voxels, _, _ = _random_voxels(batch=2, shape=(4, 3, 5), density=0.4, seed=8)
    book = build_subm_rulebook(voxels, 3, lookup=lookup)
    expected = _brute_force_pairs(voxels.indices, (4, 3, 5), 3)
    for k, want in enumerate(expected):
        if k == book.center:
            assert book.in_rows[k] is None and want == {(i, i) for i in range(voxels.num_active)}
            continue
        got = set(zip(book.in_rows[k].tolist(), book.out_rows[k].tolist()))
        assert got == want, f"offset {k}"
    assert book.num_pairs == sum(len(p) for p in expected) - voxels.num_active


def test_large_grid_uses_sorted_keys_and_matches():
    # 2 x 256 x 256 x 128 = 16.8M cells > the dense-table limit: auto must take the searchsorted path
    g = torch.Generator().manual_seed(10)
    shape = (256, 256, 128)
    centres = torch.randint(1, 120, (40, 3), generator=g)
    offsets = torch.tensor(list(itertools.product((0, 1), repeat=3)))
    xyz = (centres[:, None] + offsets[None]).reshape(-1, 3)
    idx = torch.cat([torch.randint(0, 2, (xyz.shape[0], 1), generator=g), xyz], 1).unique(dim=0)
    voxels = SparseVoxels(torch.randn(idx.shape[0], 3, generator=g, dtype=torch.float64), idx, shape, 2)
    w = torch.randn(2, 3, 3, 3, 3, generator=g, dtype=torch.float64)
    auto = subm_conv3d_torch(voxels, w, algorithm="rulebook")
    sorted_ = subm_conv3d_torch(voxels, w, lookup="sorted", algorithm="rulebook")
    dense_table = subm_conv3d_torch(voxels, w, lookup="dense", algorithm="rulebook")
    assert torch.equal(auto, sorted_)
    torch.testing.assert_close(auto, dense_table, rtol=0, atol=1e-12)
    assert ("torch_rulebook", (3, 3, 3), "auto") in voxels._cache
    for lookup in ("auto", "sorted", "dense"):  # the neighbour table of each lookup's rulebook
        gathered = subm_conv3d_torch(voxels, w, lookup=lookup, algorithm="gather_gemm")
        torch.testing.assert_close(gathered, auto, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- container and switch
def test_sparse_voxels_validation():
    f = torch.randn(2, 3)
    with pytest.raises(ValueError, match="duplicate"):
        SparseVoxels(f, torch.tensor([[0, 1, 1, 1], [0, 1, 1, 1]]), SHAPE, 1)
    with pytest.raises(ValueError, match="x"):
        SparseVoxels(f, torch.tensor([[0, 5, 1, 1], [0, 1, 1, 1]]), SHAPE, 1)
    with pytest.raises(ValueError, match="batch"):
        SparseVoxels(f, torch.tensor([[1, 0, 1, 1], [0, 1, 1, 1]]), SHAPE, 1)
    with pytest.raises(ValueError, match="z"):
        SparseVoxels(f, torch.tensor([[0, 0, 1, -1], [0, 1, 1, 1]]), SHAPE, 1)
    with pytest.raises(ValueError, match="integer"):
        SparseVoxels(f, torch.zeros(2, 4), SHAPE, 1)
    with pytest.raises(ValueError, match=r"\(M, 4\)"):
        SparseVoxels(f, torch.zeros(2, 3, dtype=torch.long), SHAPE, 1)
    with pytest.raises(ValueError, match="rows"):
        SparseVoxels(f, torch.zeros(3, 4, dtype=torch.long), SHAPE, 1)
    with pytest.raises(ValueError, match="spatial_shape"):
        SparseVoxels(f, torch.zeros(2, 4, dtype=torch.long), (5, 6), 1, check=False)
    voxels = SparseVoxels(f, torch.tensor([[0, 1, 1, 1], [0, 2, 1, 1]]), SHAPE, 1)
    with pytest.raises(ValueError, match="channels"):
        SubMConv3d(4, 4, backend="torch")(voxels)
    with pytest.raises(ValueError, match="odd"):
        SubMConv3d(3, 4, kernel_size=2)
    with pytest.raises(ValueError, match="backend"):
        SubMConv3d(3, 4, backend="cuda")


def test_dense_roundtrip_and_non_contiguous_indices():
    voxels, dense, mask = _random_voxels(seed=11)
    torch.testing.assert_close(voxels.to_dense(), dense)
    # ``mask.nonzero()`` is column-major; the container must store contiguous int32 indices
    assert voxels.indices.is_contiguous() and voxels.indices.dtype == torch.int32
    shuffled = SparseVoxels(voxels.features.flip(0), voxels.indices.long().flip(0).t().contiguous().t(), SHAPE, 2)
    for backend in ("torch", "spconv") if HAS_SPCONV else ("torch",):
        conv = _conv(backend)
        torch.testing.assert_close(conv(shuffled).features.flip(0), conv(voxels).features, rtol=0, atol=1e-5)


def test_backend_switch_reports_and_guards():
    # on CPU "auto" is the torch backend (spconv 2.3.8 CPU is racy with >1 thread and wrong in float64)
    assert sparse_conv_backend_available("cpu", torch.float32) == "torch"
    assert sparse_conv_backend_available("cpu", torch.float64) == "torch"
    auto = _conv("auto", dtype=torch.float64)
    voxels, dense, mask = _random_voxels(dtype=torch.float64, seed=12)
    assert auto.resolved_backend(voxels) == "torch"
    torch.testing.assert_close(auto(voxels).features, _dense_reference(dense, mask, auto.weight), rtol=0, atol=1e-12)
    if HAS_SPCONV:
        assert _conv("spconv").resolved_backend(_random_voxels()[0]) == "spconv"
        with pytest.raises(ValueError, match="float"):
            _conv("spconv", dtype=torch.float64)(voxels)
    else:
        with pytest.raises(ValueError, match="importable"):
            _conv("spconv")


@needs_spconv
def test_spconv_cpu_is_correct_with_several_threads():
    # spconv's own CPU conv gives wrong sums on >1 thread about half the time; the wrapper pins 1 thread
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        voxels, dense, mask = _random_voxels(seed=15, channels=16, density=0.6)
        conv = _conv("spconv", in_ch=16, out_ch=16)
        ref = _dense_reference(dense, mask, conv.weight)
        for _ in range(8):
            fresh = SparseVoxels(voxels.features, voxels.indices, SHAPE, 2)
            torch.testing.assert_close(conv(fresh).features, ref, rtol=0, atol=1e-5)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("algorithm", sc.TORCH_ALGORITHMS)
def test_rulebook_is_cached_and_shared(algorithm, monkeypatch):
    monkeypatch.setattr(sc, "TORCH_ALGORITHM", algorithm)
    voxels, _, _ = _random_voxels(seed=13)
    conv1, conv2 = _conv("torch", out_ch=3), _conv("torch", in_ch=3, out_ch=5, seed=2)
    hidden = conv1(voxels)
    book = voxels._cache[("torch_rulebook", (3, 3, 3), "auto")]
    table = book._neighbours
    assert (table is not None) == (algorithm == "gather_gemm")  # auto takes the rulebook at this fill
    conv2(hidden)
    assert hidden._cache is voxels._cache and voxels._cache[("torch_rulebook", (3, 3, 3), "auto")] is book
    assert book._neighbours is table  # the neighbour table is kept on the rulebook, built once


@pytest.mark.parametrize("algorithm", sc.TORCH_ALGORITHMS)
def test_autocast_bfloat16_runs_close(algorithm, monkeypatch):
    monkeypatch.setattr(sc, "TORCH_ALGORITHM", algorithm)
    voxels, dense, mask = _random_voxels(seed=14)
    conv = _conv("torch")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = conv(voxels).features
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), _dense_reference(dense, mask, conv.weight), rtol=0.05, atol=0.05)


def test_site_check_is_one_host_read_and_query_sets_check_only_in_debug_mode(monkeypatch):
    from hybridocc.geometry import VoxelGrid
    from hybridocc.model.transformer import QuerySet
    from hybridocc.ops import debug

    reads = []
    real = torch.Tensor.tolist
    monkeypatch.setattr(torch.Tensor, "tolist", lambda self: reads.append(1) or real(self))
    SparseVoxels(torch.randn(3, 2), torch.tensor([[0, 1, 1, 1], [0, 2, 1, 1], [0, 4, 5, 6]]), SHAPE, 1)
    assert len(reads) == 1
    grid = VoxelGrid((0.0, 0.0, 0.0), (5.0, 6.0, 7.0), SHAPE)
    dup = QuerySet(batch=torch.zeros(2, dtype=torch.long), index=torch.tensor([[1, 1, 1], [1, 1, 1]]), grid=grid,
                   batch_size=1)  # not from a mask: a duplicate that from_mask can never produce
    with debug.checks(False):
        reads.clear()
        sv = dup.sparse_voxels(torch.randn(2, 3))
        assert reads == [] and sv.indices.shape == (2, 4)
        assert dup.sparse_voxels(torch.randn(2, 5)).indices is sv.indices  # cached on the QuerySet
    dup.clear_cache()
    with debug.checks(), pytest.raises(ValueError, match="duplicate"):
        dup.sparse_voxels(torch.randn(2, 3))
