"""conv_backend=auto picks spconv exactly where it is correct: CUDA tensors with a CUDA build of spconv
(float32/16), never CPU (racy with threads) or a CPU-only build on CUDA, never with two spconv
distributions installed. The spconv module, its build flag and the installed distributions are
monkeypatched, so these run on a CPU machine."""

from __future__ import annotations

import pytest
import torch

from hybridocc.ops import sparse_conv as sc

CUDA, CPU = torch.device("cuda"), torch.device("cpu")


@pytest.fixture
def fake_spconv(monkeypatch):
    """Set (importable, cuda_build, distributions) of a pretend spconv install."""

    def install(importable=True, cuda_build=True, dists=("spconv-cu126",)):
        monkeypatch.setattr(sc, "_spconv_module", lambda: object() if importable else None)
        monkeypatch.setattr(sc, "_spconv_cuda_build", lambda: cuda_build)
        monkeypatch.setattr(sc, "spconv_distributions", lambda: tuple(dists))

    return install


def test_auto_picks_spconv_for_cuda_tensors_with_a_cuda_build(fake_spconv):
    fake_spconv()
    assert sc.sparse_conv_backend_available(CUDA, torch.float32) == "spconv"
    assert sc.sparse_conv_backend_available(CUDA, torch.float16) == "spconv"
    assert sc._resolve_backend("auto", CUDA, torch.float32) == "spconv"
    assert sc._resolve_backend("spconv", CUDA, torch.float32) == "spconv"
    assert sc._resolve_backend("torch", CUDA, torch.float32) == "torch"


def test_auto_keeps_torch_where_spconv_would_be_wrong(fake_spconv):
    fake_spconv()
    assert sc._resolve_backend("auto", CUDA, torch.bfloat16) == "torch"  # not a spconv CUDA dtype
    assert sc._resolve_backend("auto", CUDA, torch.float64) == "torch"
    assert sc._resolve_backend("auto", CPU, torch.float32) == "torch"  # CPU spconv only on request
    assert sc._resolve_backend("spconv", CPU, torch.float32) == "spconv"
    with pytest.raises(ValueError, match="only correct for"):
        sc._resolve_backend("spconv", CPU, torch.float64)


def test_a_cpu_only_build_on_cuda_says_how_to_get_the_cuda_one(fake_spconv):
    fake_spconv(cuda_build=False, dists=("spconv",))
    assert sc._resolve_backend("auto", CUDA, torch.float32) == "torch"
    with pytest.raises(ValueError, match=r"CPU-only build .*pip install -e \.\[cuda\]"):
        sc._resolve_backend("spconv", CUDA, torch.float32)


def test_two_spconv_distributions_are_refused_with_the_fix(fake_spconv):
    fake_spconv(dists=("spconv", "spconv-cu126"))
    assert sc._resolve_backend("auto", CUDA, torch.float32) == "torch"
    with pytest.raises(ValueError, match=r"several spconv distributions .*spconv, spconv-cu126.*pip uninstall"):
        sc._resolve_backend("spconv", CUDA, torch.float32)


def test_no_spconv_means_torch(fake_spconv):
    fake_spconv(importable=False, dists=())
    assert sc.sparse_conv_backend_available(CUDA, torch.float32) == "torch"
    with pytest.raises(ValueError, match="not importable"):
        sc._resolve_backend("spconv", CUDA, torch.float32)


def test_the_real_install_here():
    """On this project's CPU machines: the CPU wheel at most, so auto is torch for both devices."""
    dists = sc.spconv_distributions()
    assert all(d == "spconv" or d.startswith("spconv-cu") for d in dists)
    if not torch.cuda.is_available():
        assert sc.sparse_conv_backend_available(CPU) == "torch"


def test_torch_backend_in_bf16_sums_offsets_in_float32():
    """bf16 features and weight: output and input gradient bf16, close to the float32 result of the same
    (bf16-rounded) inputs: one rounding at the end, not one per kernel offset."""
    g = torch.Generator().manual_seed(0)
    mask = torch.rand(1, 6, 6, 6, generator=g) < 0.6
    dense = torch.randn(1, 8, 6, 6, 6, generator=g) * mask[:, None]
    vox = sc.SparseVoxels.from_dense(dense, mask)
    w = torch.randn(8, 3, 3, 3, 8, generator=g) / 15
    fb = vox.features.bfloat16().requires_grad_(True)
    wb = w.bfloat16().requires_grad_(True)
    out = sc.subm_conv3d_torch(vox.replace_features(fb), wb)
    ref_f = fb.detach().float().requires_grad_(True)
    ref = sc.subm_conv3d_torch(vox.replace_features(ref_f), wb.detach().float())
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), ref, rtol=8e-3, atol=8e-3)  # bf16 has 8 bits of mantissa
    out.float().square().sum().backward()
    ref.square().sum().backward()
    assert fb.grad.dtype == torch.bfloat16
    torch.testing.assert_close(fb.grad.float(), ref_f.grad, rtol=3e-2, atol=3e-2)
