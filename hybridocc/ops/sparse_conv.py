"""Submanifold sparse 3D convolution with a backend switch: spconv when usable, pure PyTorch otherwise.

Sparse tensors are :class:`SparseVoxels`: features (M, C) at active sites indices (M, 4) int32
``[batch, x, y, z]`` of a grid ``spatial_shape = (X, Y, Z)``. Flat key of a site:
``((b * X + x) * Y + y) * Z + z`` (C order, batch outermost).

:class:`SubMConv3d` computes, at every active site ``s`` and only there (output rows in input order),
``out[s] = bias + sum_{o in kernel} W[:, o] @ in[s + o - k // 2]`` over the active neighbours: the
cross-correlation of ``F.conv3d(dense, W, padding=k // 2)`` evaluated at the active sites, where
``dense`` is zero outside them.

Weight layout, identical for both backends (so a state_dict is portable): spconv's
``weight (out, kx, ky, kz, in)``; the dense equivalent is ``weight.permute(0, 4, 1, 2, 3)``.

Backends:
- ``"torch"``: a rulebook (for each kernel offset, the pairs (input row, output row) of active
  neighbours) built from the sorted flat keys with ``torch.searchsorted``, or a dense int32 lookup
  table of B*X*Y*Z entries when that is below :data:`DENSE_LOOKUP_LIMIT`. The rulebook is cached on the
  :class:`SparseVoxels` and shared by :meth:`SparseVoxels.replace_features` and the conv output. No dense
  X*Y*Z*C tensor is ever made; custom autograd functions keep only features, weight and the tables for
  backward. Two algorithms (``algorithm=`` of :func:`subm_conv3d_torch`, default the module switch
  :data:`TORCH_ALGORITHM` = ``"auto"``), equal to float rounding (tested against each other and against
  autograd of dense ``F.conv3d``):

  * ``"rulebook"`` (the reference): per offset a gather, a matmul and an ``index_add_`` (each output row
    receives at most one contribution per offset, so the result is deterministic); backward likewise.
  * ``"gather_gemm"`` (implicit im2col): a neighbour table (M, K) int32 (the input row at each offset, or
    the sentinel M for an appended zero row), derived once from the rulebook and kept on it; forward is
    ``features_padded[nbr] (rows, K*Cin) @ W (K*Cin, Cout)`` per row chunk of at most
    :data:`GATHER_CHUNK_BYTES` (2 MiB on CPU: cache-sized blocks were fastest at 1 thread; at least 1,024
    rows with more threads; 64 MiB elsewhere), in float32 on CPU as oneDNN's 1x1 convolution rather than
    torch.mm's MKL GEMM (:data:`CPU_FP32_GEMM`, :class:`_ChunkGemm`: 1.2-1.5x faster here);
    backward has no scatter: grad_W sums ``im2col^T @ grad_out`` over chunks (the gather recomputed) and
    grad_in is ``gather(grad_out_padded, nbr) @ W_flipped`` by submanifold symmetry (derivation at
    :class:`_SubMGatherGemmFunction`). It multiplies the inactive taps by zero rows, so it wins where the
    rulebook's per-pair index traffic costs more than those wasted multiply-adds: many sites, small
    channel counts, dense neighbourhoods.
  * ``"auto"`` (:func:`choose_torch_algorithm`): gather_gemm iff M >= :data:`GATHER_GEMM_MIN_SITES` and
    ``fill * (1 + c (Cin + Cout) / (Cin * Cout)) >= 1`` (fill = active taps / (M * K); c = 24 at 1 CPU
    thread and on accelerators, 64 with more CPU threads); else rulebook.

  The thresholds are fitted to per-level timings of both algorithms at the demo's and nuScenes' sparse
  levels (``benchmarks/bench_ops.py --only subm_paths``; docs/performance.md, docs/measurements.md).
  bf16 / fp16 on a CPU without a native GEMM for them (oneDNN probe; AVX2-only CPUs) multiply float32
  copies of each chunk in the gather path (a bf16 matmul there is a scalar loop: 12.5 s vs 0.21 s);
  the rulebook path keeps bf16 matmuls (demo V4 C 32 fwd+bwd in bf16: 1.6 s vs 0.13 s gather_gemm).
- ``"spconv"``: ``spconv.pytorch`` (via :func:`hybridocc.compat.import_spconv`). Pitfalls of spconv
  2.3.8 on CPU, measured here and guarded: wrong sums with more than one intra-op thread (a race in
  its gather-mm-scatter; we run it single-threaded), wrong sums in float64 (refused), indices read
  ignoring strides (``mask.nonzero().int()`` is column-major: we store contiguous int32), and a
  wrong weight view for 1x1x1 kernels (we do those as a plain matmul in both backends).
- ``"auto"``: spconv for CUDA tensors when the installed spconv is a CUDA build (float32/16; the
  ``cuda`` extra, ``pip install -e .[cuda]``, installs one), otherwise torch. On CPU the torch backend
  is correct on any thread count and within ~1.6x of single-threaded spconv (forward on par; see
  benchmarks/bench_ops.py). Two spconv distributions at once (the CPU ``spconv`` and a
  ``spconv-cuXXX``, which overwrite each other's files) make spconv unusable, with a message saying so.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from hybridocc.compat import import_spconv
from hybridocc.ops.precision import native_reduced_precision

BACKENDS = ("auto", "spconv", "torch")
# Above this many B*X*Y*Z cells the torch backend uses sorted keys + searchsorted instead of a table.
DENSE_LOOKUP_LIMIT = 8 * 1024 * 1024
# torch backend algorithms (see the module docstring); TORCH_ALGORITHM is the default of subm_conv3d_torch
TORCH_ALGORITHMS = ("auto", "gather_gemm", "rulebook")
TORCH_ALGORITHM = "auto"
# "auto" (choose_torch_algorithm) takes gather_gemm when M >= GATHER_GEMM_MIN_SITES and
#   fill * (1 + GATHER_GEMM_INDEX_COST * (Cin + Cout) / (Cin * Cout)) >= 1,
# fill = active taps / (M * K): gather-GEMM multiplies the inactive taps by zero rows, the rulebook path
# skips them but pays per pair for an index_select of Cin and an index_add_ of Cout values, worth about
# GATHER_GEMM_INDEX_COST multiply-adds each once M is past the cache (CPU, 1 thread; fitted to the
# measurements in docs/measurements.md). Below GATHER_GEMM_MIN_SITES both are a few ms; the rulebook is kept
# there. The demo's levels (~1k-17k sites) are above it: gather_gemm is faster there.
GATHER_GEMM_MIN_SITES = 512
GATHER_GEMM_INDEX_COST = 24.0
# byte budget of one (rows, K * C) gathered block of the gather-GEMM path (bounds its temporaries). On CPU a
# block that stays in cache is fastest (measured, 1 thread: 2 MiB the fastest of 0.25 - 64 MiB, by 1.0-1.9x
# against 0.25 MiB and 2-4x against 64 MiB); on accelerators fewer, larger blocks (fewer kernel launches),
# still far below the activations.
GATHER_CHUNK_BYTES = 2 * 1024 * 1024
GATHER_CHUNK_BYTES_ACCELERATOR = 64 * 1024 * 1024
# With more than one intra-op thread on CPU the GEMM of a cache-sized block is too short to split: blocks get
# at least GATHER_CHUNK_MIN_ROWS_THREADED rows (within GATHER_CHUNK_BYTES_THREADED), and the index traffic of
# the rulebook path, which parallelises worse than a GEMM, counts GATHER_GEMM_INDEX_COST_THREADED
# multiply-adds per value. Measured on the 2-core AVX-512 VM, 2 threads, at the nuScenes bench's sparse levels
# (Occ3D frame, fill 0.69; median of 7, configs interleaved): 1,024 rows the fastest or within noise of it of
# 128 - 2,048 and the 2 MiB budget at V2 / V3 / V4 (C 256 / 128 / 64) in float32 and bf16 (forward, V2 fp32
# 0.30 -> 0.18 s, V4 bf16 0.13 -> 0.12 s), and gather_gemm faster than the rulebook path at all three (fp32
# 1.2 - 1.4x, bf16 1.6 - 2.1x), which the 1-thread cost (24) gave to the rulebook at V2 / V3. At 1 thread
# (the demo's ranks) nothing changes: there the 2 MiB blocks stay the fastest.
GATHER_CHUNK_MIN_ROWS_THREADED = 1024
GATHER_CHUNK_BYTES_THREADED = 32 * 1024 * 1024
GATHER_GEMM_INDEX_COST_THREADED = 64.0
# float32 GEMM of the gather path on CPU: "onednn" (a 1x1 convolution, :class:`_ChunkGemm`) or "mm" (torch.mm,
# MKL). oneDNN is 1.2-1.5x faster on CPU (class docstring); "mm" is kept as the reference.
CPU_FP32_GEMM = "onednn"
_SPCONV_CPU_DTYPES = (torch.float32,)
_SPCONV_CUDA_DTYPES = (torch.float32, torch.float16)


# ----------------------------------------------------------------------------- container
class SparseVoxels:
    """Active sites of a batch of voxel grids and their features.

    features (M, C) float; indices (M, 4) integer ``[batch, x, y, z]`` (stored as contiguous int32);
    spatial_shape (X, Y, Z); batch_size B. Sites must be unique and inside the grid; ``check=True``
    verifies this (one sort of the flat keys, reused by the torch backend; one host read). Callers whose
    sites are valid by construction (``QuerySet.sparse_voxels``) pass ``check=False`` outside debug mode. Treat as immutable:
    derived tensors (rulebooks) are cached per instance and shared with :meth:`replace_features`.
    """

    def __init__(self, features: Tensor, indices: Tensor, spatial_shape: Sequence[int], batch_size: int,
                 *, check: bool = True, _cache: dict | None = None) -> None:
        if not isinstance(features, Tensor) or features.dim() != 2 or not features.is_floating_point():
            raise ValueError(f"SparseVoxels.features: expected a float tensor (M, C), got "
                             f"{getattr(features, 'shape', type(features))} {getattr(features, 'dtype', '')}")
        if not isinstance(indices, Tensor) or indices.dim() != 2 or indices.shape[1] != 4:
            raise ValueError(f"SparseVoxels.indices: expected (M, 4) [batch, x, y, z], got "
                             f"{tuple(getattr(indices, 'shape', ()))}")
        if indices.is_floating_point() or indices.is_complex() or indices.dtype == torch.bool:
            raise ValueError(f"SparseVoxels.indices: expected an integer tensor, got dtype {indices.dtype}")
        if indices.shape[0] != features.shape[0]:
            raise ValueError(f"SparseVoxels: {features.shape[0]} feature rows but {indices.shape[0]} index rows")
        if indices.device != features.device:
            raise ValueError(f"SparseVoxels: indices on {indices.device}, features on {features.device}")
        shape = tuple(int(s) for s in spatial_shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ValueError(f"SparseVoxels.spatial_shape: expected 3 positive ints (X, Y, Z), got {spatial_shape}")
        if int(batch_size) < 1:
            raise ValueError(f"SparseVoxels.batch_size: expected >= 1, got {batch_size}")
        if int(batch_size) * math.prod(shape) >= 2 ** 62:
            raise ValueError(f"SparseVoxels: grid {shape} x batch {batch_size} too large for int64 keys")
        self.features = features
        # contiguous int32: spconv requires int32 and ignores strides (e.g. of ``mask.nonzero().int()``)
        self.indices = indices.to(torch.int32).contiguous()
        self.spatial_shape = shape
        self.batch_size = int(batch_size)
        self._cache: dict = {} if _cache is None else _cache
        if check:
            self._check_sites()

    # ------------------------------------------------------------------ basics
    @property
    def num_active(self) -> int:
        return self.features.shape[0]

    @property
    def num_channels(self) -> int:
        return self.features.shape[1]

    @property
    def device(self) -> torch.device:
        return self.features.device

    def __repr__(self) -> str:
        return (f"SparseVoxels(M={self.num_active}, C={self.num_channels}, spatial_shape={self.spatial_shape}, "
                f"batch_size={self.batch_size}, dtype={self.features.dtype}, device={self.device})")

    def replace_features(self, features: Tensor) -> "SparseVoxels":
        """Same sites (and cached rulebooks), new features (M, C')."""
        if features.dim() != 2 or features.shape[0] != self.num_active:
            raise ValueError(f"replace_features: expected ({self.num_active}, C), got {tuple(features.shape)}")
        return SparseVoxels(features, self.indices, self.spatial_shape, self.batch_size, check=False,
                            _cache=self._cache)

    def flat_keys(self) -> Tensor:
        """(M,) int64 flat keys ``((b * X + x) * Y + y) * Z + z``."""
        if "keys" not in self._cache:
            _, y, z = self.spatial_shape
            x_dim = self.spatial_shape[0]
            i = self.indices.long()
            self._cache["keys"] = ((i[:, 0] * x_dim + i[:, 1]) * y + i[:, 2]) * z + i[:, 3]
        return self._cache["keys"]

    def sorted_keys(self) -> tuple[Tensor, Tensor]:
        """(sorted keys (M,), permutation (M,)) with ``keys[perm] == sorted``."""
        if "sorted" not in self._cache:
            self._cache["sorted"] = torch.sort(self.flat_keys(), stable=True)
        return self._cache["sorted"]

    def _check_sites(self) -> None:
        """Sites inside the grid and unique: one host read (per-axis min / max and a duplicate flag)."""
        if self.num_active == 0:
            return
        limits = (self.batch_size, *self.spatial_shape)
        keys, _ = self.sorted_keys()  # keys of out-of-grid sites are meaningless, but then the range check fails first
        dup = (keys[1:] == keys[:-1]).any().to(torch.int64).view(1)
        summary = torch.cat([self.indices.amin(dim=0).long(), self.indices.amax(dim=0).long(), dup]).tolist()
        lo, hi, has_dup = summary[:4], summary[4:8], summary[8]
        for axis, name in enumerate(("batch", "x", "y", "z")):
            if lo[axis] < 0 or hi[axis] >= limits[axis]:
                raise ValueError(f"SparseVoxels.indices[:, {axis}] ({name}) spans [{lo[axis]}, {hi[axis]}], "
                                 f"expected within [0, {limits[axis] - 1}]")
        if has_dup:
            raise ValueError("SparseVoxels.indices: duplicate sites (each [batch, x, y, z] must appear once)")

    # ------------------------------------------------------------------ dense conversion
    @classmethod
    def from_dense(cls, dense: Tensor, mask: Tensor) -> "SparseVoxels":
        """dense (B, C, X, Y, Z), mask (B, X, Y, Z) bool -> sites where mask, in C order of [b, x, y, z]."""
        if dense.dim() != 5 or mask.shape != (dense.shape[0], *dense.shape[2:]) or mask.dtype != torch.bool:
            raise ValueError(f"from_dense: expected dense (B, C, X, Y, Z) and bool mask (B, X, Y, Z), got "
                             f"{tuple(dense.shape)} and {tuple(mask.shape)} {mask.dtype}")
        idx = mask.nonzero()
        feats = dense.permute(0, 2, 3, 4, 1)[mask]
        return cls(feats, idx, dense.shape[2:], dense.shape[0], check=False)

    def to_dense(self) -> Tensor:
        """(B, C, X, Y, Z), zeros at inactive sites. Memory heavy: for tests and small grids."""
        x, y, z = self.spatial_shape
        out = self.features.new_zeros(self.batch_size * x * y * z, self.num_channels)
        out = out.index_put((self.flat_keys(),), self.features)
        return out.view(self.batch_size, x, y, z, self.num_channels).permute(0, 4, 1, 2, 3)


# ----------------------------------------------------------------------------- rulebook (torch backend)
def _kernel_tuple(kernel_size: int | Sequence[int]) -> tuple[int, int, int]:
    ks = (kernel_size,) * 3 if isinstance(kernel_size, int) else tuple(int(k) for k in kernel_size)
    if len(ks) != 3 or any(k < 1 or k % 2 == 0 for k in ks):
        raise ValueError(f"kernel_size: submanifold conv needs odd sizes (one or three ints), got {kernel_size}")
    return ks


class SubMRulebook:
    """For each flat kernel offset k (C order over (kx, ky, kz)): rows ``in_rows[k]`` feed
    ``out_rows[k]`` through ``weight[:, k]``. The centre offset maps every row to itself and is
    stored as ``None``. ``num_sites`` (M, the number of active sites) and ``device`` are needed by
    :meth:`neighbours` only."""

    def __init__(self, kernel_size: tuple[int, int, int], in_rows: list[Tensor | None],
                 out_rows: list[Tensor | None], num_sites: int | None = None,
                 device: torch.device | str | None = None) -> None:
        self.kernel_size = kernel_size
        self.in_rows = in_rows
        self.out_rows = out_rows
        self.center = len(in_rows) // 2
        self.num_sites = None if num_sites is None else int(num_sites)
        ref = next((r for r in in_rows if r is not None), None)
        self.device = torch.device(device) if device is not None else (ref.device if ref is not None else
                                                                        torch.device("cpu"))
        self._neighbours: Tensor | None = None

    @property
    def num_pairs(self) -> int:
        return sum(int(r.numel()) for r in self.in_rows if r is not None)

    def neighbours(self) -> Tensor:
        """(M, K) neighbour table of the gather-GEMM path: ``nbr[s, k]`` is the input row at
        ``s + delta_k`` or the sentinel M (an appended zero row) where that neighbour is inactive. int32
        (half the memory of int64, and a faster gather index on CPU) while M < 2**31 - 1, else int64.
        Built from the pairs on first use (K - 1 scatters, no host sync) and kept on the rulebook."""
        if self._neighbours is None:
            if self.num_sites is None:
                raise ValueError("SubMRulebook.neighbours: the rulebook was made without num_sites (M)")
            m, k_total, device = self.num_sites, len(self.in_rows), self.device
            dtype = torch.int32 if m < 2 ** 31 - 1 else torch.long
            nbr = torch.full((m, k_total), m, dtype=dtype, device=device)
            nbr[:, self.center] = torch.arange(m, dtype=dtype, device=device)
            for k, (rin, rout) in enumerate(zip(self.in_rows, self.out_rows)):
                if k != self.center:
                    nbr[:, k].index_put_((rout,), rin.to(dtype))  # output site rout reads input row rin at offset k
            self._neighbours = nbr
        return self._neighbours


def build_subm_rulebook(voxels: SparseVoxels, kernel_size: int | Sequence[int], lookup: str = "auto") -> SubMRulebook:
    """Neighbour pairs of every active site for a submanifold kernel.

    lookup: ``"dense"`` (int32 table over all B*X*Y*Z cells), ``"sorted"`` (searchsorted on the
    sorted keys) or ``"auto"`` (dense below :data:`DENSE_LOOKUP_LIMIT` cells). Only half of the
    offsets are searched; offset -d is the mirror of offset d (swap input and output rows).
    """
    ks = _kernel_tuple(kernel_size)
    if lookup not in ("auto", "dense", "sorted"):
        raise ValueError(f"lookup: expected 'auto', 'dense' or 'sorted', got {lookup!r}")
    x_dim, y_dim, z_dim = voxels.spatial_shape
    cells = voxels.batch_size * x_dim * y_dim * z_dim
    if lookup == "auto":
        lookup = "dense" if cells <= DENSE_LOOKUP_LIMIT else "sorted"
    n_offsets = ks[0] * ks[1] * ks[2]
    in_rows: list[Tensor | None] = [None] * n_offsets
    out_rows: list[Tensor | None] = [None] * n_offsets
    m = voxels.num_active
    device = voxels.device
    if m == 0:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        for k in range(n_offsets):
            if k != n_offsets // 2:
                in_rows[k], out_rows[k] = empty, empty
        return SubMRulebook(ks, in_rows, out_rows, 0, device)

    keys = voxels.flat_keys()
    coords = voxels.indices[:, 1:].long()
    rows = torch.arange(m, device=device)
    if lookup == "dense":
        table = torch.full((cells,), -1, dtype=torch.int32, device=device)
        table[keys] = rows.to(torch.int32)
    else:
        sorted_keys, perm = voxels.sorted_keys()
    # per axis and per shift: does coordinate + shift stay inside the grid? (M,) bool each
    inside = [[(coords[:, a] + (t - ks[a] // 2) >= 0) & (coords[:, a] + (t - ks[a] // 2) < voxels.spatial_shape[a])
               for t in range(ks[a])] for a in range(3)]
    half = n_offsets // 2  # offsets before the centre; the rest are their mirrors
    if half == 0:  # 1x1x1: the centre only
        return SubMRulebook(ks, in_rows, out_rows, m, device)
    valid_all, nkeys_all = [], []
    for k in range(half):
        i, j, l = k // (ks[1] * ks[2]), (k // ks[2]) % ks[1], k % ks[2]
        dx, dy, dz = i - ks[0] // 2, j - ks[1] // 2, l - ks[2] // 2
        valid = inside[0][i] & inside[1][j] & inside[2][l]
        valid_all.append(valid)
        nkeys_all.append(torch.where(valid, keys + ((dx * y_dim + dy) * z_dim + dz), keys))
    valid, nkeys = torch.stack(valid_all), torch.stack(nkeys_all)  # (K/2, M) each
    if lookup == "dense":
        found_row = table[nkeys].long()
        hit = valid & (found_row >= 0)
    else:
        pos = torch.searchsorted(sorted_keys, nkeys.reshape(-1)).clamp_max(m - 1).view(half, m)  # (K/2·M,) -> (K/2, M)
        hit = valid & (sorted_keys[pos] == nkeys)
        found_row = perm[pos]
    # all offsets' pairs at once (2 host syncs per rulebook: the nonzero and the per-offset counts, instead
    # of two masked selections per offset); nonzero is row-major, so each offset keeps its rows ascending
    k_idx, out_all = hit.nonzero(as_tuple=True)  # output site s ...
    in_all = found_row[k_idx, out_all]           # ... reads its neighbour s + delta
    counts = hit.sum(1).tolist()
    for k, out_k, in_k in zip(range(half), out_all.split(counts), in_all.split(counts)):
        in_rows[k], out_rows[k] = in_k, out_k
        mirror = n_offsets - 1 - k  # offset -delta: the neighbour reads s
        in_rows[mirror], out_rows[mirror] = out_k, in_k
    return SubMRulebook(ks, in_rows, out_rows, m, device)


def _acc_dtype(dtype: torch.dtype) -> torch.dtype:
    """Sums over the kernel offsets run in at least float32 (bf16/fp16 inputs: one rounding at the end)."""
    return torch.promote_types(dtype, torch.float32)


class _SubMConvFunction(torch.autograd.Function):
    """features (M, Cin), weight (Cout, K, Cin), rulebook -> (M, Cout). Saves only the inputs."""

    @staticmethod
    def forward(ctx, features: Tensor, weight: Tensor, rulebook: SubMRulebook) -> Tensor:
        ctx.save_for_backward(features, weight)
        ctx.rulebook = rulebook
        c, acc = rulebook.center, _acc_dtype(features.dtype)
        out = (features @ weight[:, c].t()).to(acc)
        for k, (rin, rout) in enumerate(zip(rulebook.in_rows, rulebook.out_rows)):
            if k == c or rin.numel() == 0:
                continue
            out.index_add_(0, rout, (features.index_select(0, rin) @ weight[:, k].t()).to(acc))
        return out.to(features.dtype)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        features, weight = ctx.saved_tensors
        rulebook: SubMRulebook = ctx.rulebook
        need_f, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_out = grad_out.contiguous()
        c, acc = rulebook.center, _acc_dtype(features.dtype)
        grad_f = (grad_out @ weight[:, c]).to(acc) if need_f else None
        grad_w = torch.zeros_like(weight) if need_w else None
        if need_w:
            grad_w[:, c] = grad_out.t() @ features
        for k, (rin, rout) in enumerate(zip(rulebook.in_rows, rulebook.out_rows)):
            if k == c or rin.numel() == 0:
                continue
            g = grad_out.index_select(0, rout)
            if need_f:
                grad_f.index_add_(0, rin, (g @ weight[:, k]).to(acc))
            if need_w:
                grad_w[:, k] = g.t() @ features.index_select(0, rin)
        return (None if grad_f is None else grad_f.to(features.dtype)), grad_w, None


def _gather_rows(rows_padded: Tensor, nbr: Tensor) -> Tensor:
    """rows_padded (M + 1, C) (last row zero), nbr (m, K) -> (m, K * C): row s is the concatenation over
    the offsets k of ``rows_padded[nbr[s, k]]`` (an implicit im2col of the sparse grid)."""
    m, k_total = nbr.shape
    return rows_padded.index_select(0, nbr.reshape(-1)).view(m, k_total * rows_padded.shape[1])  # (m*K, C) -> (m, K*C)


def _cpu_threaded(device: torch.device) -> bool:
    """CPU with more than one intra-op thread (the thread-aware chunking and cost above apply)."""
    return device.type == "cpu" and torch.get_num_threads() > 1


def _chunk_rows(k_total: int, channels: int, element_size: int, device: torch.device) -> int:
    """Rows per chunk so that one (rows, K * channels) gathered block stays within the byte budget of the
    device (:data:`GATHER_CHUNK_BYTES` on CPU, :data:`GATHER_CHUNK_BYTES_ACCELERATOR` elsewhere); on a
    multi-threaded CPU at least :data:`GATHER_CHUNK_MIN_ROWS_THREADED` rows within
    :data:`GATHER_CHUNK_BYTES_THREADED`."""
    row_bytes = max(1, k_total * channels * element_size)
    budget = GATHER_CHUNK_BYTES if device.type == "cpu" else GATHER_CHUNK_BYTES_ACCELERATOR
    rows = max(1, budget // row_bytes)
    if _cpu_threaded(device):
        rows = max(rows, min(GATHER_CHUNK_MIN_ROWS_THREADED, max(1, GATHER_CHUNK_BYTES_THREADED // row_bytes)))
    return rows


def _zero_row_appended(rows: Tensor) -> Tensor:
    """(M, C) -> (M + 1, C) contiguous, the extra row zero (the target of the sentinel neighbour M)."""
    return torch.cat([rows, rows.new_zeros(1, rows.shape[1])])


def _gemm_dtype(dtype: torch.dtype, device: torch.device) -> torch.dtype:
    """The dtype the gather-GEMM multiplies in: the input dtype, except bf16 / fp16 on a CPU without a
    native GEMM for it (:func:`hybridocc.ops.precision.native_reduced_precision`; without one torch's bf16
    matmul is a scalar loop, measured on AVX2: 12.5 s vs 0.21 s for the same float32 GEMM): then float32
    copies of each chunk, faster there, and one rounding at the end."""
    if device.type == "cpu" and dtype in (torch.bfloat16, torch.float16) and not native_reduced_precision(dtype, "cpu"):
        return torch.float32
    return dtype


def _mm_into(dst: Tensor, a: Tensor, b: Tensor) -> None:
    """dst = a @ b (b already in the GEMM dtype; a cast to it; the product cast to dst's dtype)."""
    if a.dtype == b.dtype == dst.dtype:
        torch.mm(a, b, out=dst)
    else:
        dst.copy_(a.to(b.dtype) @ b)


def _use_onednn_gemm(b: Tensor) -> bool:
    """float32 GEMMs on CPU go through oneDNN (as a 1x1 convolution) when :data:`CPU_FP32_GEMM` is
    "onednn" and torch has oneDNN; torch.mm's float32 CPU GEMM is MKL's, bf16 is oneDNN's already."""
    return (CPU_FP32_GEMM == "onednn" and b.device.type == "cpu" and b.dtype == torch.float32
            and torch.backends.mkldnn.is_available() and torch.backends.mkldnn.enabled)


class _ChunkGemm:
    """``dst = a @ b`` for the row chunks of one call, b (K, N) in the GEMM dtype, prepared once.

    On CPU in float32 (:func:`_use_onednn_gemm`) the product is oneDNN's 1x1 convolution: a (m, K) is read
    as the channels-last image (1, K, m, 1) (a view), the weight is b^T (N, K, 1, 1) (one copy per call,
    not per chunk), and the channels-last (1, N, m, 1) result is copied into dst (m, N). Measured on the
    2-core AVX-512 VM (2 threads, median of 5, in turn): a whole forward of the nuScenes bench's sparse
    convs 1.46x / 1.26x / 1.36x faster than with torch.mm (V4 C 64 534 -> 366 ms, V3 C 128 352 -> 279 ms,
    V2 C 256 278 -> 205 ms; a second run 1.32x / 1.29x / 1.20x); MKL's sgemm reached 50-80 GFLOP/s on these
    narrow products, oneDNN 80-113."""

    def __init__(self, b: Tensor) -> None:
        self.b = b
        self.conv_weight = None
        if _use_onednn_gemm(b):
            self.conv_weight = b.t().contiguous().view(b.shape[1], b.shape[0], 1, 1)  # (K, N) -> (N, K, 1, 1)

    def __call__(self, dst: Tensor, a: Tensor) -> None:
        if self.conv_weight is None:
            _mm_into(dst, a, self.b)
            return
        m, k = a.shape
        image = a.to(torch.float32).contiguous().view(1, m, 1, k).permute(0, 3, 1, 2)  # (1, K, m, 1) channels-last
        out = F.conv2d(image, self.conv_weight)  # (1, N, m, 1), channels-last
        dst.copy_(out.permute(0, 2, 3, 1).reshape(m, -1))  # -> (m, N), a view


class _SubMGatherGemmFunction(torch.autograd.Function):
    """features (M, Cin), weight (Cout, K, Cin), neighbour table (M, K) -> (M, Cout), as one GEMM per row
    chunk: ``out[s] = sum_k W[:, k] @ f[nbr[s, k]] = concat_k(f[nbr[s, k]]) @ W_r``, with
    ``W_r = W.permute(1, 2, 0).reshape(K * Cin, Cout)`` (row ``k * Cin + c`` is ``W[:, k, c]``).

    Backward, with no scatter:
      grad_W_r = sum over chunks  im2col(f)_chunk^T @ grad_out_chunk   (the gather recomputed per chunk);
      grad_f[j] = sum_{(s, k): nbr[s, k] = j} W[:, k]^T grad_out[s]. For a submanifold kernel j is the
      neighbour of s at offset k (delta_k) iff s is the neighbour of j at offset K - 1 - k (delta_{K-1-k} =
      -delta_k: C order over odd sizes), so grad_f[j] = sum_k W[:, K-1-k]^T grad_out[nbr[j, k]], i.e.
      ``im2col(grad_out) @ W_t`` with ``W_t = W.flip(1).permute(1, 0, 2).reshape(K * Cout, Cin)``.
    Saves only the inputs; the (chunk, K * C) temporaries are bounded by :data:`GATHER_CHUNK_BYTES`.
    bf16 / fp16: each output row is one GEMM over all K * Cin products (accumulated in float32 by the
    GEMM, or computed on float32 copies, :func:`_gemm_dtype`), rounded once; grad_W sums its chunks in
    float32.
    """

    @staticmethod
    def forward(ctx, features: Tensor, weight: Tensor, nbr: Tensor) -> Tensor:
        ctx.save_for_backward(features, weight, nbr)
        m, k_total = nbr.shape
        c_out, c_in = weight.shape[0], weight.shape[2]
        gemm = _gemm_dtype(features.dtype, features.device)
        w_r = weight.permute(1, 2, 0).reshape(k_total * c_in, c_out).to(gemm)  # (Cout, K, Cin) -> (K*Cin, Cout)
        out = features.new_empty(m, c_out)
        if m == 0:
            return out
        f_pad = _zero_row_appended(features)
        step = _chunk_rows(k_total, c_in, features.element_size(), features.device)
        gemm_into = _ChunkGemm(w_r)
        for s in range(0, m, step):
            gemm_into(out[s:s + step], _gather_rows(f_pad, nbr[s:s + step]))
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        features, weight, nbr = ctx.saved_tensors
        need_f, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        m, k_total = nbr.shape
        c_out, c_in = weight.shape[0], weight.shape[2]
        grad_out = grad_out.to(features.dtype).contiguous()
        acc, gemm = _acc_dtype(features.dtype), _gemm_dtype(features.dtype, features.device)
        grad_f = features.new_zeros(m, c_in) if need_f else None
        grad_w_r = torch.zeros(k_total * c_in, c_out, dtype=acc, device=weight.device) if need_w else None
        if m > 0 and (need_f or need_w):
            f_pad = _zero_row_appended(features) if need_w else None
            g_pad = _zero_row_appended(grad_out) if need_f else None
            grad_f_into = None
            if need_f:  # (Cout, K, Cin) -> (K*Cout, Cin), offsets reversed
                grad_f_into = _ChunkGemm(weight.flip(1).permute(1, 0, 2).reshape(k_total * c_out, c_in).to(gemm))
            step = _chunk_rows(k_total, max(c_in, c_out), features.element_size(), features.device)
            for s in range(0, m, step):
                rows = nbr[s:s + step]
                if need_w:
                    part = _gather_rows(f_pad, rows).t().to(gemm)  # (K*Cin, m)
                    g_rows = grad_out[s:s + step].to(gemm)
                    if gemm == acc:
                        grad_w_r.addmm_(part, g_rows)
                    else:  # bf16 / fp16 GEMM: one rounding per chunk, the chunks summed in float32
                        grad_w_r += (part @ g_rows).to(acc)
                if need_f:
                    grad_f_into(grad_f[s:s + step], _gather_rows(g_pad, rows))
        grad_w = None
        if need_w:  # (K*Cin, Cout) -> (Cout, K, Cin)
            grad_w = grad_w_r.view(k_total, c_in, c_out).permute(2, 0, 1).to(weight.dtype).contiguous()
        return grad_f, grad_w, None


def choose_torch_algorithm(rulebook: SubMRulebook, in_channels: int, out_channels: int) -> str:
    """The torch algorithm "auto" runs: "gather_gemm" where its cost model says it is faster (at least
    :data:`GATHER_GEMM_MIN_SITES` sites and enough active taps for the channel counts, see
    :data:`GATHER_GEMM_INDEX_COST`), else "rulebook". Reads only tensor sizes (no host sync)."""
    m, k_total = rulebook.num_sites, len(rulebook.in_rows)
    if not m or m < GATHER_GEMM_MIN_SITES or k_total == 1:
        return "rulebook"
    fill = (rulebook.num_pairs + m) / (m * k_total)
    cost = GATHER_GEMM_INDEX_COST_THREADED if _cpu_threaded(rulebook.device) else GATHER_GEMM_INDEX_COST
    per_pair = 1.0 + cost * (in_channels + out_channels) / (in_channels * out_channels)
    return "gather_gemm" if fill * per_pair >= 1.0 else "rulebook"


def subm_conv3d_torch(voxels: SparseVoxels, weight: Tensor, lookup: str = "auto",
                      algorithm: str | None = None) -> Tensor:
    """Pure-PyTorch submanifold conv. weight (out, kx, ky, kz, in) -> features (M, out), no bias.

    algorithm: ``"gather_gemm"`` (neighbour table + one GEMM per row chunk), ``"rulebook"`` (per offset
    gather / matmul / index_add, the reference) or ``"auto"`` (:func:`choose_torch_algorithm`); None reads
    the module-level :data:`TORCH_ALGORITHM`. Both use the same cached rulebook (the neighbour table is
    derived from it once and kept on it).
    """
    algorithm = TORCH_ALGORITHM if algorithm is None else algorithm
    if algorithm not in TORCH_ALGORITHMS:
        raise ValueError(f"subm_conv3d_torch.algorithm: expected one of {TORCH_ALGORITHMS}, got {algorithm!r}")
    if weight.dim() != 5 or weight.shape[4] != voxels.num_channels:
        raise ValueError(f"subm_conv3d_torch.weight: expected (out, kx, ky, kz, {voxels.num_channels}), got "
                         f"{tuple(weight.shape)}")
    ks = tuple(int(k) for k in weight.shape[1:4])
    key = ("torch_rulebook", ks, lookup)
    if key not in voxels._cache:
        voxels._cache[key] = build_subm_rulebook(voxels, ks, lookup)
    rulebook: SubMRulebook = voxels._cache[key]
    if algorithm == "auto":
        algorithm = choose_torch_algorithm(rulebook, weight.shape[4], weight.shape[0])
    flat_w = weight.reshape(weight.shape[0], -1, weight.shape[-1])  # (out, K, in)
    with torch.autocast(device_type=voxels.device.type, enabled=False):
        if algorithm == "gather_gemm":
            return _SubMGatherGemmFunction.apply(voxels.features, flat_w, rulebook.neighbours())
        return _SubMConvFunction.apply(voxels.features, flat_w, rulebook)


# ----------------------------------------------------------------------------- spconv backend
@functools.lru_cache(maxsize=1)
def _spconv_module():
    return import_spconv()


def spconv_importable() -> bool:
    """True when ``spconv.pytorch`` imports (through the compat shim)."""
    return _spconv_module() is not None


@functools.lru_cache(maxsize=1)
def spconv_distributions() -> tuple[str, ...]:
    """Installed spconv distributions ("spconv" = the CPU wheel, "spconv-cu126", ...), sorted."""
    from importlib import metadata

    names = set()
    for dist in metadata.distributions():
        name = (dist.metadata["Name"] or "").lower().replace("_", "-")
        if name == "spconv" or name.startswith("spconv-cu"):
            names.add(name)
    return tuple(sorted(names))


def _spconv_cuda_build() -> bool:
    """True when the importable spconv was built with CUDA (``spconv.cppconstants.CPU_ONLY_BUILD`` false)."""
    from spconv.cppconstants import CPU_ONLY_BUILD

    return not CPU_ONLY_BUILD


def _spconv_usable(device: torch.device, dtype: torch.dtype, explicit: bool) -> tuple[bool, str]:
    """Can spconv run this input correctly? ``explicit``: the user asked for backend="spconv"."""
    if _spconv_module() is None:
        return False, "spconv is not importable"
    dists = spconv_distributions()
    if len(dists) > 1:
        return False, (f"several spconv distributions are installed ({', '.join(dists)}) and overwrite each "
                       f"other's files; keep one: pip uninstall -y {' '.join(dists)} && pip install "
                       "spconv-cu126 (CUDA) or spconv (CPU)")
    if device.type == "cpu":
        if dtype not in _SPCONV_CPU_DTYPES:
            return False, f"spconv on CPU is only correct for {_SPCONV_CPU_DTYPES}, got {dtype}"
        # CPU spconv is racy with several intra-op threads; it only runs on request, single-threaded
        return explicit, "" if explicit else "auto prefers the torch backend on CPU"
    if device.type == "cuda":
        if not _spconv_cuda_build():
            return False, ("the installed spconv is a CPU-only build (for CUDA tensors: pip uninstall -y spconv "
                           "&& pip install -e .[cuda], which installs spconv-cu126)")
        ok = dtype in _SPCONV_CUDA_DTYPES
        return ok, "" if ok else f"spconv on CUDA supports {_SPCONV_CUDA_DTYPES}, got {dtype}"
    return False, f"spconv does not support device {device}"


@functools.lru_cache(maxsize=64)
def _spconv_engine(in_channels: int, out_channels: int, kernel_size: tuple[int, int, int]):
    """A spconv SubMConv3d used only for its conv routine (its own weight is never read)."""
    sp = _spconv_module()
    return sp.SubMConv3d(in_channels, out_channels, list(kernel_size), bias=False,
                         indice_key="hybridocc_subm_{}x{}x{}".format(*kernel_size))


def _spconv_call(voxels: SparseVoxels, features: Tensor, weight: Tensor, training: bool) -> Tensor:
    """spconv submanifold conv of ``features`` at ``voxels``' sites; reuses/stores spconv's rulebook."""
    sp = _spconv_module()
    engine = _spconv_engine(weight.shape[4], weight.shape[0], tuple(weight.shape[1:4]))
    cache_key = ("spconv_indice_dict",)
    cached = voxels._cache.get(cache_key)
    tensor = sp.SparseConvTensor(features.contiguous(), voxels.indices, list(voxels.spatial_shape),
                                 voxels.batch_size, indice_dict=dict(cached) if cached else None)
    result = engine._conv_forward(training, tensor, weight.contiguous(), None)
    voxels._cache[cache_key] = result.indice_dict
    return result.features


@contextlib.contextmanager
def _single_thread():
    """spconv 2.3.8's CPU gather-mm-scatter gives wrong sums with >1 intra-op thread (measured: ~half
    of the forward calls on 2 threads); run it on one thread. Process-global while it lasts."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class _SpconvCPUFunction(torch.autograd.Function):
    """spconv on CPU, forward and backward each on a single thread (backward recomputes spconv's
    forward under autograd, which reuses the cached rulebook)."""

    @staticmethod
    def forward(ctx, features: Tensor, weight: Tensor, voxels: SparseVoxels, training: bool) -> Tensor:
        ctx.save_for_backward(features, weight)
        ctx.voxels, ctx.training = voxels, training
        with _single_thread(), torch.no_grad():
            return _spconv_call(voxels, features, weight, training)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        features, weight = ctx.saved_tensors
        f = features.detach().requires_grad_(ctx.needs_input_grad[0])
        w = weight.detach().requires_grad_(ctx.needs_input_grad[1])
        inputs = [t for t in (f, w) if t.requires_grad]
        with _single_thread(), torch.enable_grad():
            out = _spconv_call(ctx.voxels, f, w, ctx.training)
            grads = iter(torch.autograd.grad(out, inputs, grad_out))
        grad_f = next(grads) if f.requires_grad else None
        grad_w = next(grads) if w.requires_grad else None
        return grad_f, grad_w, None, None


def subm_conv3d_spconv(voxels: SparseVoxels, weight: Tensor, training: bool) -> Tensor:
    """spconv submanifold conv. weight (out, kx, ky, kz, in) -> features (M, out), no bias."""
    if voxels.device.type == "cpu":
        return _SpconvCPUFunction.apply(voxels.features, weight, voxels, training)
    return _spconv_call(voxels, voxels.features, weight, training)


# ----------------------------------------------------------------------------- backend selection
def sparse_conv_backend_available(device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> str:
    """Backend that ``backend="auto"`` uses for tensors of this device and dtype: "spconv" or "torch"."""
    ok, _ = _spconv_usable(torch.device(device), dtype, explicit=False)
    return "spconv" if ok else "torch"


def _resolve_backend(backend: str, device: torch.device, dtype: torch.dtype) -> str:
    if backend == "torch":
        return "torch"
    ok, why = _spconv_usable(device, dtype, explicit=backend == "spconv")
    if backend == "spconv" and not ok:
        raise ValueError(f"SubMConv3d(backend='spconv'): {why}; use backend='torch' or 'auto'")
    return "spconv" if ok else "torch"


# ----------------------------------------------------------------------------- module
class SubMConv3d(nn.Module):
    """Submanifold 3D convolution on :class:`SparseVoxels`; outputs at the input sites, same order.

    weight (out_channels, kx, ky, kz, in_channels) (spconv layout, for both backends); bias (out,).
    Init: uniform(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and bias, fan_in = in * kx * ky * kz.
    backend: "auto" | "spconv" | "torch" (chosen per call for "auto", see the module docstring).
    Under autocast the computation runs in the autocast dtype.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | Sequence[int] = 3,
                 bias: bool = False, backend: str = "auto") -> None:
        super().__init__()
        if backend not in BACKENDS:
            raise ValueError(f"SubMConv3d.backend: expected one of {BACKENDS}, got {backend!r}")
        if in_channels < 1 or out_channels < 1:
            raise ValueError(f"SubMConv3d: channels must be >= 1, got {in_channels} -> {out_channels}")
        if backend == "spconv" and _spconv_module() is None:
            raise ValueError("SubMConv3d(backend='spconv'): spconv is not importable")
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.kernel_size = _kernel_tuple(kernel_size)
        self.backend = backend
        self.weight = nn.Parameter(torch.empty(out_channels, *self.kernel_size, in_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        bound = 1.0 / math.sqrt(self.in_channels * math.prod(self.kernel_size))
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"bias={self.bias is not None}, backend={self.backend!r}")

    def resolved_backend(self, voxels: SparseVoxels) -> str:
        """The backend this module would use for ``voxels`` ("spconv" or "torch")."""
        return _resolve_backend(self.backend, voxels.device, self._compute_dtype(voxels))

    def _compute_dtype(self, voxels: SparseVoxels) -> torch.dtype:
        dev = voxels.device.type
        if torch.is_autocast_enabled(dev):
            return torch.get_autocast_dtype(dev)
        return voxels.features.dtype

    def forward(self, voxels: SparseVoxels) -> SparseVoxels:
        if not isinstance(voxels, SparseVoxels):
            raise ValueError(f"SubMConv3d: expected SparseVoxels, got {type(voxels).__name__}")
        if voxels.num_channels != self.in_channels:
            raise ValueError(f"SubMConv3d: input has {voxels.num_channels} channels, expected {self.in_channels}")
        dtype = self._compute_dtype(voxels)
        weight = self.weight.to(dtype)
        src = voxels if voxels.features.dtype == dtype else voxels.replace_features(voxels.features.to(dtype))
        if voxels.num_active == 0 or self.kernel_size == (1, 1, 1):  # no neighbours: a matmul
            out = src.features @ weight[:, self.kernel_size[0] // 2, self.kernel_size[1] // 2,
                                        self.kernel_size[2] // 2].t()
        elif _resolve_backend(self.backend, voxels.device, dtype) == "spconv":
            out = subm_conv3d_spconv(src, weight, self.training)
        else:
            out = subm_conv3d_torch(src, weight)
        if self.bias is not None:
            out = out + self.bias.to(dtype)
        return voxels.replace_features(out)
