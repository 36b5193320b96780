"""The torch backend's gather-GEMM algorithm: its neighbour table against brute force, the submanifold
symmetry its backward relies on, gradcheck in float64, and values / gradients against the rulebook
path and against autograd of the dense F.conv3d reference (batch > 1, empty input, grid-border sites,
1x1x1 and non-cubic kernels, bias, several row chunks, bf16); plus the "auto" choice and the switch."""

from __future__ import annotations

import itertools

import pytest
import torch
import torch.nn.functional as F

from hybridocc.ops import SparseVoxels, SubMConv3d, build_subm_rulebook
from hybridocc.ops import sparse_conv as sc
from hybridocc.ops.sparse_conv import choose_torch_algorithm, subm_conv3d_torch

SHAPE = (5, 6, 7)
KERNELS = [(1, 1, 1), (3, 3, 3), (5, 5, 5), (3, 1, 5), (1, 3, 3)]


def _voxels(batch=2, shape=SHAPE, channels=3, density=0.5, dtype=torch.float32, seed=0):
    """Random sites in each batch element plus all 8 corners of every grid (border sites); also the
    zero-filled dense grid (B, C, X, Y, Z) and the mask (B, X, Y, Z)."""
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(batch, *shape, generator=g) < density
    for corner in itertools.product(*[(0, s - 1) for s in shape]):
        mask[(slice(None), *corner)] = True
    dense = torch.randn(batch, channels, *shape, generator=g, dtype=dtype) * mask[:, None]
    return SparseVoxels.from_dense(dense, mask), dense, mask


def _weight(c_out, ks, c_in, dtype=torch.float32, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(c_out, *ks, c_in, generator=g, dtype=dtype) / (c_in * ks[0] * ks[1] * ks[2]) ** 0.5


def _brute_force_neighbours(indices, shape, ks):
    """(M, K) table by loops: the row of site s + delta_k, or M where it is inactive or off the grid."""
    rows = {tuple(r): i for i, r in enumerate(indices.tolist())}
    m = len(rows)
    offsets = list(itertools.product(*[range(k) for k in ks]))  # C order over (kx, ky, kz)
    table = torch.full((m, len(offsets)), m, dtype=torch.long)
    for s, (b, x, y, z) in enumerate(indices.tolist()):
        for k, (i, j, l) in enumerate(offsets):
            n = (b, x + i - ks[0] // 2, y + j - ks[1] // 2, z + l - ks[2] // 2)
            if all(0 <= n[a + 1] < shape[a] for a in range(3)) and n in rows:
                table[s, k] = rows[n]
    return table


def _dense_reference(dense_feats_fn, mask, weight, bias=None):
    """F.conv3d(padding=k//2) of the zero-filled dense grid built from sparse features, read at the sites."""
    pad = tuple(k // 2 for k in weight.shape[1:4])
    out = F.conv3d(dense_feats_fn(), weight.permute(0, 4, 1, 2, 3), bias=bias, padding=pad)
    return out.permute(0, 2, 3, 4, 1)[mask]


def _scatter_dense(feats, mask):
    """(M, C) features at mask's sites (C order) -> (B, C, X, Y, Z), differentiable in feats."""
    dense = feats.new_zeros(*mask.shape, feats.shape[1])  # (B, X, Y, Z, C)
    return dense.index_put((mask,), feats).permute(0, 4, 1, 2, 3)


# ----------------------------------------------------------------------------- the neighbour table
@pytest.mark.parametrize("lookup", ["dense", "sorted"])
@pytest.mark.parametrize("ks", [(3, 3, 3), (3, 1, 5), (1, 1, 1)])
def test_neighbour_table_matches_brute_force(lookup, ks):
    voxels, _, _ = _voxels(batch=2, shape=(4, 3, 5), density=0.4, seed=2)
    table = build_subm_rulebook(voxels, ks, lookup=lookup).neighbours()
    assert table.dtype == torch.int32 and table.shape == (voxels.num_active, ks[0] * ks[1] * ks[2])
    assert torch.equal(table.long(), _brute_force_neighbours(voxels.indices, (4, 3, 5), ks))


@pytest.mark.parametrize("ks", [(3, 3, 3), (5, 3, 1)])
def test_neighbour_table_is_symmetric(ks):
    """The backward's premise: nbr[s, k] = j (active) iff nbr[j, K-1-k] = s."""
    voxels, _, _ = _voxels(density=0.6, seed=3)
    table = build_subm_rulebook(voxels, ks).neighbours().long()
    m, k_total = table.shape
    s_idx, k_idx = (table < m).nonzero(as_tuple=True)
    j = table[s_idx, k_idx]
    assert torch.equal(table[j, k_total - 1 - k_idx], s_idx)
    assert int((table < m).sum()) == build_subm_rulebook(voxels, ks).num_pairs + m


def test_neighbour_table_is_built_once_and_needs_num_sites():
    voxels, _, _ = _voxels(seed=4)
    book = build_subm_rulebook(voxels, 3)
    assert book.neighbours() is book.neighbours()
    bare = sc.SubMRulebook(book.kernel_size, book.in_rows, book.out_rows)
    with pytest.raises(ValueError, match="num_sites"):
        bare.neighbours()
    assert choose_torch_algorithm(bare, 3, 3) == "rulebook"


# ----------------------------------------------------------------------------- values and gradients
def test_gradcheck_float64():
    voxels, _, _ = _voxels(batch=2, shape=(3, 4, 3), channels=2, density=0.5, dtype=torch.float64, seed=5)
    feats = voxels.features.clone().requires_grad_(True)
    for ks in [(3, 3, 3), (3, 1, 5)]:
        weight = _weight(3, ks, 2, dtype=torch.float64).requires_grad_(True)
        assert torch.autograd.gradcheck(
            lambda f, w: subm_conv3d_torch(voxels.replace_features(f), w, algorithm="gather_gemm"), (feats, weight))


@pytest.mark.parametrize("ks", KERNELS)
@pytest.mark.parametrize("batch", [1, 3])
def test_matches_autograd_of_the_dense_reference(ks, batch):
    voxels, dense, mask = _voxels(batch=batch, channels=5, seed=6 + batch)
    feats = voxels.features.clone().requires_grad_(True)
    weight = _weight(4, ks, 5).requires_grad_(True)
    upstream = torch.randn(voxels.num_active, 4, generator=torch.Generator().manual_seed(1))
    out = subm_conv3d_torch(voxels.replace_features(feats), weight, algorithm="gather_gemm")
    grad_f, grad_w = torch.autograd.grad((out * upstream).sum(), (feats, weight))

    ref_f = voxels.features.clone().requires_grad_(True)
    ref_w = weight.detach().clone().requires_grad_(True)
    ref = _dense_reference(lambda: _scatter_dense(ref_f, mask), mask, ref_w)
    ref_grad_f, ref_grad_w = torch.autograd.grad((ref * upstream).sum(), (ref_f, ref_w))
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-5)
    torch.testing.assert_close(grad_f, ref_grad_f, rtol=0, atol=1e-5)
    torch.testing.assert_close(grad_w, ref_grad_w, rtol=0, atol=1e-4)
    assert grad_w.abs().max() > 0.1 and grad_f.abs().max() > 0.1


@pytest.mark.parametrize("gemm", ["onednn", "mm"])
@pytest.mark.parametrize("budget", [1, 700, 16 * 1024 * 1024])
@pytest.mark.parametrize("channels", [(8, 16), (16, 8)])
def test_equals_the_rulebook_path_at_any_chunking(budget, channels, gemm, monkeypatch):
    """1 byte: one row per chunk; 700 bytes: a few rows and a ragged last chunk; 16 MiB: one chunk. Both
    float32 CPU GEMMs (oneDNN's 1x1 convolution and torch.mm)."""
    monkeypatch.setattr(sc, "CPU_FP32_GEMM", gemm)
    monkeypatch.setattr(sc, "GATHER_CHUNK_BYTES", budget)
    monkeypatch.setattr(sc, "_cpu_threaded", lambda device: False)  # the 1-thread budget (threaded: below)
    c_in, c_out = channels
    voxels, _, _ = _voxels(batch=2, shape=(6, 5, 7), channels=c_in, density=0.55, seed=9)
    weight = _weight(c_out, (3, 3, 3), c_in)
    upstream = torch.randn(voxels.num_active, c_out, generator=torch.Generator().manual_seed(2))
    results = {}
    for algorithm in ("gather_gemm", "rulebook"):
        f = voxels.features.clone().requires_grad_(True)
        w = weight.clone().requires_grad_(True)
        out = subm_conv3d_torch(voxels.replace_features(f), w, algorithm=algorithm)
        results[algorithm] = (out, *torch.autograd.grad((out * upstream).sum(), (f, w)))
    for a, b in zip(results["gather_gemm"], results["rulebook"]):  # weight gradients ~ 10: float32 rounding
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    rows = sc._chunk_rows(27, max(c_in, c_out), 4, torch.device("cpu"))
    assert rows == max(1, budget // (27 * max(c_in, c_out) * 4))
    assert rows == 1 or rows * 27 * max(c_in, c_out) * 4 <= budget


@pytest.mark.skipif(not torch.backends.mkldnn.is_available(), reason="torch without oneDNN")
def test_float32_cpu_gemm_goes_through_onednn(monkeypatch):
    """CPU_FP32_GEMM = "onednn": every chunk's product (forward and the feature gradient) is one 1x1
    convolution, equal to torch.mm's; "mm" and float64 make none."""
    convs = []
    real = sc.F.conv2d
    monkeypatch.setattr(sc.F, "conv2d", lambda *a, **k: convs.append(a[0].shape) or real(*a, **k))
    monkeypatch.setattr(sc, "_cpu_threaded", lambda device: False)
    monkeypatch.setattr(sc, "GATHER_CHUNK_BYTES", 27 * 8 * 4 * 7)  # 7 rows per chunk
    voxels, _, _ = _voxels(batch=1, shape=(5, 5, 5), channels=8, density=0.6, seed=3)
    weight = _weight(8, (3, 3, 3), 8)
    for gemm, dtype, want in (("onednn", torch.float32, True), ("mm", torch.float32, False),
                              ("onednn", torch.float64, False)):
        monkeypatch.setattr(sc, "CPU_FP32_GEMM", gemm)
        convs.clear()
        f = voxels.features.to(dtype).requires_grad_(True)
        out = subm_conv3d_torch(voxels.replace_features(f), weight.to(dtype), algorithm="gather_gemm")
        (grad_f,) = torch.autograd.grad(out.square().sum(), f)
        chunks = -(-voxels.num_active // 7)
        assert len(convs) == (2 * chunks if want else 0)
        assert all(s[0] == 1 and s[1] == 27 * 8 and s[3] == 1 for s in convs)  # (1, K*C, rows, 1)
        if gemm == "onednn" and dtype == torch.float32:
            monkeypatch.setattr(sc, "CPU_FP32_GEMM", "mm")
            f_mm = voxels.features.clone().requires_grad_(True)
            out_mm = subm_conv3d_torch(voxels.replace_features(f_mm), weight, algorithm="gather_gemm")
            torch.testing.assert_close(out, out_mm, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(grad_f, torch.autograd.grad(out_mm.square().sum(), f_mm)[0], rtol=1e-5, atol=1e-4)


def test_module_with_bias_and_only_one_gradient(monkeypatch):
    """SubMConv3d (bias added outside the op) and backward with only the weight / only the features."""
    monkeypatch.setattr(sc, "TORCH_ALGORITHM", "gather_gemm")
    voxels, dense, mask = _voxels(channels=3, seed=10)
    torch.manual_seed(0)
    conv = SubMConv3d(3, 4, (3, 1, 5), bias=True, backend="torch")
    out = conv(voxels)  # features need no gradient: only weight and bias get one
    out.features.square().sum().backward()
    ref_conv = SubMConv3d(3, 4, (3, 1, 5), bias=True, backend="torch")
    ref_conv.load_state_dict(conv.state_dict())
    ref = _dense_reference(lambda: dense, mask, ref_conv.weight, ref_conv.bias)
    ref.square().sum().backward()
    torch.testing.assert_close(out.features, ref, rtol=0, atol=1e-5)
    torch.testing.assert_close(conv.weight.grad, ref_conv.weight.grad, rtol=0, atol=1e-4)
    torch.testing.assert_close(conv.bias.grad, ref_conv.bias.grad, rtol=0, atol=1e-4)

    feats = voxels.features.clone().requires_grad_(True)  # the weight frozen: only the features
    weight = _weight(4, (3, 3, 3), 3)
    out = subm_conv3d_torch(voxels.replace_features(feats), weight, algorithm="gather_gemm")
    (grad_f,) = torch.autograd.grad(out.sum(), (feats,))
    ref_f = voxels.features.clone().requires_grad_(True)
    (ref_grad_f,) = torch.autograd.grad(_dense_reference(lambda: _scatter_dense(ref_f, mask), mask, weight).sum(),
                                        (ref_f,))
    torch.testing.assert_close(grad_f, ref_grad_f, rtol=0, atol=1e-5)


def test_empty_input_and_non_contiguous_features():
    empty = SparseVoxels(torch.zeros(0, 3), torch.zeros(0, 4, dtype=torch.long), SHAPE, 2)
    feats = torch.zeros(0, 3, requires_grad=True)
    weight = _weight(4, (3, 3, 3), 3).requires_grad_(True)
    out = subm_conv3d_torch(empty.replace_features(feats), weight, algorithm="gather_gemm")
    assert out.shape == (0, 4)
    grad_f, grad_w = torch.autograd.grad(out.sum(), (feats, weight))
    assert grad_f.shape == (0, 3) and grad_w.shape == weight.shape and grad_w.abs().max() == 0

    voxels, dense, mask = _voxels(channels=3, seed=11)
    strided = voxels.features.t().contiguous().t()  # same values, column-major strides
    assert not strided.is_contiguous()
    out = subm_conv3d_torch(voxels.replace_features(strided), weight.detach(), algorithm="gather_gemm")
    torch.testing.assert_close(out, _dense_reference(lambda: dense, mask, weight.detach()), rtol=0, atol=1e-5)


def test_isolated_sites_read_only_the_zero_row():
    """Sites with no active neighbour (incl. the same cell in another batch element and keys adjacent across
    a z row wrap): every off-centre tap is the sentinel, so the output is the centre tap alone."""
    z = SHAPE[2]
    idx = torch.tensor([[0, 2, 2, 2], [1, 2, 2, 2], [0, 0, 0, z - 1], [0, 0, 2, 0]])
    feats = torch.randn(4, 3)
    weight = _weight(4, (3, 3, 3), 3)
    voxels = SparseVoxels(feats, idx, SHAPE, 2)
    out = subm_conv3d_torch(voxels, weight, algorithm="gather_gemm")
    table = voxels._cache[("torch_rulebook", (3, 3, 3), "auto")].neighbours()
    assert int((table != 4).sum()) == 4  # only the centre column points at real rows
    torch.testing.assert_close(out, feats @ weight[:, 1, 1, 1].t(), rtol=0, atol=1e-6)


@pytest.mark.parametrize("native_bf16_gemm", [True, False])
def test_bf16_sums_the_taps_in_float32(native_bf16_gemm, monkeypatch):
    """bf16 features and weight: bf16 output / gradients close to the float32 result of the same
    (bf16-rounded) inputs, i.e. one rounding at the end and not one per tap; with the CPU's bf16 GEMM
    and with float32 copies (what a CPU without a native bf16 GEMM gets)."""
    monkeypatch.setattr(sc, "native_reduced_precision", lambda dtype, device: native_bf16_gemm)
    cpu = torch.device("cpu")
    assert sc._gemm_dtype(torch.bfloat16, cpu) == (torch.bfloat16 if native_bf16_gemm else torch.float32)
    assert sc._gemm_dtype(torch.bfloat16, torch.device("cuda")) == torch.bfloat16
    assert sc._gemm_dtype(torch.float32, cpu) == torch.float32 and sc._gemm_dtype(torch.float64, cpu) == torch.float64
    g = torch.Generator().manual_seed(0)
    mask = torch.rand(1, 6, 6, 6, generator=g) < 0.8
    dense = torch.randn(1, 16, 6, 6, 6, generator=g) * mask[:, None]
    vox = SparseVoxels.from_dense(dense, mask)
    w = torch.randn(16, 3, 3, 3, 16, generator=g) / 20
    fb = vox.features.bfloat16().requires_grad_(True)
    wb = w.bfloat16().requires_grad_(True)
    out = subm_conv3d_torch(vox.replace_features(fb), wb, algorithm="gather_gemm")
    ref_f = fb.detach().float().requires_grad_(True)
    ref_w = wb.detach().float().requires_grad_(True)
    ref = subm_conv3d_torch(vox.replace_features(ref_f), ref_w, algorithm="rulebook")
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), ref, rtol=8e-3, atol=8e-3)
    out.float().square().sum().backward()
    ref.square().sum().backward()
    assert fb.grad.dtype == torch.bfloat16 and wb.grad.dtype == torch.bfloat16
    torch.testing.assert_close(fb.grad.float(), ref_f.grad, rtol=3e-2, atol=3e-2)
    torch.testing.assert_close(wb.grad.float(), ref_w.grad, rtol=3e-2, atol=3e-1)


# ----------------------------------------------------------------------------- choice and switch
def test_auto_follows_the_cost_model(monkeypatch):
    """gather_gemm iff M >= GATHER_GEMM_MIN_SITES and fill * (1 + cost * (Cin + Cout) / (Cin * Cout)) >= 1."""
    monkeypatch.setattr(sc, "_cpu_threaded", lambda device: False)  # 1 thread: cost 24 (threaded: below)
    full = torch.ones(1, 6, 6, 6, dtype=torch.bool)
    dense_set = SparseVoxels.from_dense(torch.randn(1, 2, 6, 6, 6), full)   # fill 0.70 (216 sites)
    sparse_set = _voxels(batch=1, shape=(8, 8, 8), channels=2, density=0.1, seed=12)[0]
    dense_book, sparse_book = build_subm_rulebook(dense_set, 3), build_subm_rulebook(sparse_set, 3)
    fill = (dense_book.num_pairs + 216) / (216 * 27)
    assert abs(fill - 0.70) < 0.01
    assert choose_torch_algorithm(dense_book, 8, 8) == "rulebook"        # 216 sites < GATHER_GEMM_MIN_SITES
    # the default minimum (512) lets the demo's small levels take gather_gemm: 1,000 sites, fill ~0.73, C 32
    demo_like = build_subm_rulebook(SparseVoxels.from_dense(torch.randn(1, 2, 10, 10, 10),
                                                            torch.ones(1, 10, 10, 10, dtype=torch.bool)), 3)
    assert choose_torch_algorithm(demo_like, 32, 32) == "gather_gemm"
    monkeypatch.setattr(sc, "GATHER_GEMM_MIN_SITES", 0)
    assert choose_torch_algorithm(dense_book, 8, 8) == "gather_gemm"     # 0.70 * (1 + 24 * 16 / 64) = 4.9
    assert choose_torch_algorithm(dense_book, 256, 256) == "rulebook"    # 0.70 * (1 + 24 * 512 / 65536) = 0.83
    assert choose_torch_algorithm(sparse_book, 8, 8) == "rulebook"       # fill ~0.1: 0.1 * 7 = 0.7
    monkeypatch.setattr(sc, "GATHER_GEMM_INDEX_COST", 100.0)
    assert choose_torch_algorithm(sparse_book, 8, 8) == "gather_gemm"    # 0.1 * 26 > 1
    empty = SparseVoxels(torch.zeros(0, 2), torch.zeros(0, 4, dtype=torch.long), SHAPE, 1)
    assert choose_torch_algorithm(build_subm_rulebook(empty, 3), 8, 8) == "rulebook"
    monkeypatch.setattr(sc, "GATHER_GEMM_INDEX_COST", 24.0)
    monkeypatch.setattr(sc, "GATHER_GEMM_MIN_SITES", 512)

    # at the default minimum: a full 32x32x16 grid (16,384 sites, fill 0.8) at 4 channels takes gather_gemm
    big = SparseVoxels.from_dense(torch.randn(1, 4, 32, 32, 16), torch.ones(1, 32, 32, 16, dtype=torch.bool))
    calls = []
    real = sc._SubMGatherGemmFunction.apply
    monkeypatch.setattr(sc._SubMGatherGemmFunction, "apply", lambda *a: calls.append(1) or real(*a))
    weight = _weight(4, (3, 3, 3), 4)
    subm_conv3d_torch(big, weight)                                # TORCH_ALGORITHM "auto": gather_gemm here
    subm_conv3d_torch(sparse_set, _weight(3, (3, 3, 3), 2))       # ... and the rulebook here
    monkeypatch.setattr(sc, "TORCH_ALGORITHM", "rulebook")
    subm_conv3d_torch(big, weight)                                # the module switch
    subm_conv3d_torch(sparse_set, _weight(3, (3, 3, 3), 2), algorithm="gather_gemm")  # the argument beats it
    assert calls == [1, 1]


def test_bad_algorithm_and_weight_are_refused():
    voxels, _, _ = _voxels(seed=13)
    with pytest.raises(ValueError, match="algorithm"):
        subm_conv3d_torch(voxels, _weight(4, (3, 3, 3), 3), algorithm="im2col")
    with pytest.raises(ValueError, match="weight"):
        subm_conv3d_torch(voxels, _weight(4, (3, 3, 3), 5))


def test_gather_gemm_adds_no_host_sync(monkeypatch):
    """Past the rulebook build, the gather-GEMM forward and backward read nothing back to the host."""
    voxels, _, _ = _voxels(seed=14, density=0.7)
    book = build_subm_rulebook(voxels, 3)
    voxels._cache[("torch_rulebook", (3, 3, 3), "auto")] = book
    reads = []
    for name in ("item", "tolist", "__bool__", "__int__", "__index__"):
        real = getattr(torch.Tensor, name)
        monkeypatch.setattr(torch.Tensor, name, lambda self, *a, _r=real, _n=name: reads.append(_n) or _r(self, *a))
    feats = voxels.features.clone().requires_grad_(True)
    weight = _weight(4, (3, 3, 3), 3).requires_grad_(True)
    subm_conv3d_torch(voxels.replace_features(feats), weight, algorithm="gather_gemm").sum().backward()
    assert reads == [] and feats.grad is not None and weight.grad is not None


def test_threaded_cpu_chunks_and_cost(monkeypatch):
    """More than one CPU thread: blocks of at least GATHER_CHUNK_MIN_ROWS_THREADED rows within
    GATHER_CHUNK_BYTES_THREADED, the index cost GATHER_GEMM_INDEX_COST_THREADED (the nuScenes V2 shape,
    C 256 at fill 0.70, then takes gather_gemm); results equal the rulebook path at that chunking."""
    cpu = torch.device("cpu")
    monkeypatch.setattr(torch, "get_num_threads", lambda: 2)
    assert sc._cpu_threaded(cpu) and not sc._cpu_threaded(torch.device("meta"))
    assert sc._chunk_rows(27, 64, 4, cpu) == 1024                      # 2 MiB would give 303
    assert sc._chunk_rows(27, 1024, 4, cpu) == (32 * 1024 * 1024) // (27 * 1024 * 4)  # byte cap: 303 rows
    assert sc._chunk_rows(27, 4, 4, cpu) == (2 * 1024 * 1024) // (27 * 4 * 4)        # budget already larger
    full = torch.ones(1, 6, 6, 6, dtype=torch.bool)
    dense_book = build_subm_rulebook(SparseVoxels.from_dense(torch.randn(1, 2, 6, 6, 6), full), 3)
    monkeypatch.setattr(sc, "GATHER_GEMM_MIN_SITES", 0)
    assert choose_torch_algorithm(dense_book, 256, 256) == "gather_gemm"  # 0.70 * (1 + 64 * 512 / 65536) = 1.05
    monkeypatch.setattr(torch, "get_num_threads", lambda: 1)
    assert choose_torch_algorithm(dense_book, 256, 256) == "rulebook"     # 0.70 * (1 + 24 * 512 / 65536) = 0.83
    monkeypatch.setattr(torch, "get_num_threads", lambda: 2)
    monkeypatch.setattr(sc, "GATHER_CHUNK_BYTES", 1)                    # several ragged chunks of 5 rows
    monkeypatch.setattr(sc, "GATHER_CHUNK_MIN_ROWS_THREADED", 5)
    assert sc._chunk_rows(27, 8, 4, cpu) == 5
    voxels, _, _ = _voxels(batch=2, shape=(6, 5, 7), channels=8, density=0.55, seed=4)
    weight = _weight(8, (3, 3, 3), 8)
    outs = [subm_conv3d_torch(voxels, weight, algorithm=a) for a in ("gather_gemm", "rulebook")]
    torch.testing.assert_close(outs[0], outs[1], rtol=1e-5, atol=1e-5)
