"""Timings of the ops kernels (a script, not a test). Prints times and ratios.

    python benchmarks/bench_ops.py [--quick] [--device cpu|cuda]

1. ms_deform_attn at a realistic SCA size (6 cameras x 20k queries, 8 heads x 32 ch, one 116x200
   level, 4 points): forward and forward+backward; default chunking vs one chunk vs checkpointed.
2. ms_deform_attn vs ms_deform_attn_reference on a small size (the speed-up of the fast path).
3. SubMConv3d 64 -> 64, 3x3x3, on 20k active voxels of a 200x200x16 grid (two layouts: uniform random
   sites, and surface-like clustered sites with many neighbours): torch backend vs spconv.
4. The torch backend's two algorithms (``--only subm_paths``), rulebook (per-offset gather / matmul /
   index_add) vs gather-GEMM (neighbour table, one GEMM per row chunk), at the V4 sizes of the model:
   the demo's 64x64x8 grid with all 32,768 sites active (what the demo's training step sees) and a
   nuScenes 200x200x16 grid with ~89k sites: the children of an occupied 100x100x8 V3 grid of a
   plausible scene (ground + objects, tuned to the real Occ3D fixture: 88,784 sites, 18.6 active taps
   per site; ``--labels PATH`` uses a real Occ3D ``labels.npz`` instead), and at the sparse end 2,500
   isolated 2x2x2 blocks (20k sites, where ``algorithm="auto"`` keeps the rulebook); C 32 and 128;
   forward and forward+backward (features and weight gradients), median of 3 (the two timed
   alternately, so load changes on a shared machine hit both), ratios from the same run. Then each
   sparse level of the model (demo V2-V4, nuScenes V2-V4) at its width, forward+backward, with the
   algorithm ``"auto"`` picks for it.
    Run it as ``OMP_NUM_THREADS=1 python benchmarks/bench_ops.py --only subm_paths``.
5. SpatialCrossAttention at nuScenes V4 (``--only sca [--dtype bfloat16]``): the padded (B·N, max visible)
   batch vs the unpadded camera mosaic (the default), forward and forward+backward, timed alternately.
6. RayIoU (``--only rayiou [--labels PATH]``): one ``RayIoUMetric.update`` on the Occ3D grid (200x200x16)
   from 8 origins (14,040 rays each; a 35 m drive along x), the GT vs a copy shifted by one voxel, on a
   plausible generated scene or a real Occ3D ``labels.npz``; median of 3.
"""

from __future__ import annotations

import os

# On the shared 2-vCPU development VMs, OpenMP's default spin-waiting makes 2-thread torch ops 10-30x
# slower whenever the other vCPU is busy; passive waiting removes that. Must be set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import math  # noqa: E402

import torch  # noqa: E402

from harness import timeit, timeit_alternating  # noqa: E402

from hybridocc.ops import SparseVoxels, SubMConv3d, ms_deform_attn, ms_deform_attn_reference  # noqa: E402
from hybridocc.ops.sparse_conv import (  # noqa: E402
    build_subm_rulebook,
    choose_torch_algorithm,
    spconv_importable,
    subm_conv3d_torch,
)


def _msda_inputs(bn, q, m, d, shapes, p, device, dtype=torch.float32, grad=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = sum(h * w for h, w in shapes)
    lv = len(shapes)
    value = torch.randn(bn, s, m, d, generator=g, dtype=dtype).to(device)
    loc = (torch.rand(bn, q, m, lv, p, 2, generator=g, dtype=dtype) * 1.2 - 0.1).to(device)
    w = torch.rand(bn, q, m, lv, p, generator=g, dtype=dtype).to(device).softmax(-1)
    if grad:
        for t in (value, loc, w):
            t.requires_grad_(True)
    return value, torch.tensor(shapes, device=device), loc, w


def bench_msda(device: torch.device, quick: bool) -> None:
    q = 5000 if quick else 20000
    bn, m, d, shapes, p = 6, 8, 32, [(116, 200)], 4
    print(f"\n[ms_deform_attn] B*N={bn}, Q={q}, heads={m}, ch/head={d}, levels={shapes}, points={p}, "
          f"float32, {device}, threads={torch.get_num_threads()}")
    inputs = _msda_inputs(bn, q, m, d, shapes, p, device)
    grad_inputs = _msda_inputs(bn, q, m, d, shapes, p, device, grad=True)

    def fwd(**kw):
        with torch.no_grad():
            ms_deform_attn(*inputs, **kw)

    def fwd_bwd(**kw):
        out = ms_deform_attn(*grad_inputs, **kw)
        out.sum().backward()
        for t in (grad_inputs[0], grad_inputs[2], grad_inputs[3]):
            t.grad = None

    rows = [
        ("fwd, default chunks", lambda: fwd()),
        ("fwd, one chunk", lambda: fwd(chunk_size=q)),
        ("fwd+bwd, default chunks", lambda: fwd_bwd()),
        ("fwd+bwd, one chunk", lambda: fwd_bwd(chunk_size=q)),
        ("fwd+bwd, checkpointed chunks", lambda: fwd_bwd(checkpoint=True)),
    ]
    results = {}
    for name, fn in rows:
        results[name] = timeit(fn, device=device, repeats=1 if quick else 3)
        print(f"  {name:32s} {results[name]}")
    fb, f = results["fwd+bwd, default chunks"], results["fwd, default chunks"]
    print(f"  ratio fwd+bwd / fwd (default)    wall {fb / f:.2f}x, cpu {fb.cpu / f.cpu:.2f}x")

    # fast path vs explicit reference, small size
    small = dict(bn=2, q=500, m=8, d=32, shapes=[(29, 50), (15, 25)], p=4)
    s_in = _msda_inputs(device=device, **small)
    s_grad = _msda_inputs(device=device, grad=True, **small)
    ref_in = _msda_inputs(device=device, grad=True, **small)

    def small_bwd(fn, args):
        fn(*args).sum().backward()

    t_fast = timeit(lambda: ms_deform_attn(*s_in), device=device, repeats=5)
    t_ref = timeit(lambda: ms_deform_attn_reference(*s_in), device=device, repeats=5)
    t_fast_b = timeit(lambda: small_bwd(ms_deform_attn, s_grad), device=device, repeats=5)
    t_ref_b = timeit(lambda: small_bwd(ms_deform_attn_reference, ref_in), device=device, repeats=5)
    print(f"  small {small}:")
    print(f"    fwd     fast {t_fast}  reference {t_ref}  ratio ref/fast wall {t_ref / t_fast:.1f}x, "
          f"cpu {t_ref.cpu / t_fast.cpu:.1f}x")
    print(f"    fwd+bwd fast {t_fast_b}  reference {t_ref_b}  ratio ref/fast wall {t_ref_b / t_fast_b:.1f}x, "
          f"cpu {t_ref_b.cpu / t_fast_b.cpu:.1f}x")


def _sites(layout: str, n: int, shape, seed: int = 0) -> torch.Tensor:
    """(n, 4) unique [0, x, y, z] sites; 'uniform' random, or 'surface': a ground layer plus boxes."""
    g = torch.Generator().manual_seed(seed)
    x_dim, y_dim, z_dim = shape
    if layout == "uniform":
        flat = torch.randperm(x_dim * y_dim * z_dim, generator=g)[:n]
    else:
        occ = torch.zeros(shape, dtype=torch.bool)
        occ[:, :, :2] = torch.rand(x_dim, y_dim, 2, generator=g) < 0.2   # patchy ground
        for _ in range(400):                                               # objects: filled boxes
            cx, cy = torch.randint(0, x_dim - 8, (2,), generator=g).tolist()
            sx, sy, sz = torch.randint(2, 8, (3,), generator=g).tolist()
            occ[cx:cx + sx, cy:cy + sy, 2:2 + sz] = True
        flat = occ.flatten().nonzero().squeeze(1)
        flat = flat[torch.randperm(flat.numel(), generator=g)[:n]].sort().values
    xyz = torch.stack([flat // (y_dim * z_dim), (flat // z_dim) % y_dim, flat % z_dim], dim=1)
    return torch.cat([torch.zeros(len(flat), 1, dtype=torch.long), xyz], dim=1)


def bench_subm(device: torch.device, quick: bool) -> None:
    n, c, shape = 20000, 64, (200, 200, 16)
    print(f"\n[SubMConv3d] {n} active voxels, {c}->{c}, 3x3x3, grid {shape}, float32, {device}, "
          f"threads={torch.get_num_threads()}")
    backends = ["torch"] + (["spconv"] if spconv_importable() else [])
    for layout in ("uniform", "surface"):
        idx = _sites(layout, n, shape).to(device)
        feats = torch.randn(idx.shape[0], c, device=device)
        pairs = build_subm_rulebook(SparseVoxels(feats, idx, shape, 1), 3).num_pairs
        print(f"  layout={layout}: {idx.shape[0]} sites, {pairs / idx.shape[0] + 1:.1f} active taps per site")
        res = {}
        for backend in backends:
            torch.manual_seed(0)
            conv = SubMConv3d(c, c, 3, backend=backend).to(device)

            def fresh():  # rulebook built every call
                return SparseVoxels(feats, idx, shape, 1, check=False)

            cached = fresh()
            grad_feats = feats.clone().requires_grad_(True)

            def fwd(v_fn):
                with torch.no_grad():
                    conv(v_fn())

            def fwd_bwd():
                conv(cached.replace_features(grad_feats)).features.sum().backward()

            try:
                t_fresh = timeit(lambda: fwd(fresh), device=device, repeats=3)
                t_cached = timeit(lambda: fwd(lambda: cached), device=device, repeats=3)
                t_fb = timeit(fwd_bwd, device=device, repeats=3)
            except Exception as exc:  # report, keep benchmarking the other backend
                print(f"    {backend:7s} failed: {type(exc).__name__}: {exc}")
                continue
            res[backend] = (t_fresh, t_cached, t_fb)
            print(f"    {backend:7s} fwd (new rulebook) {t_fresh} | fwd (cached) {t_cached} | fwd+bwd (cached) {t_fb}")
        if len(res) == 2:
            r = [res["torch"][i] / res["spconv"][i] for i in range(3)]
            rc = [res["torch"][i].cpu / res["spconv"][i].cpu for i in range(3)]
            print(f"    ratio torch/spconv (wall | cpu): fwd new {r[0]:.2f}x | {rc[0]:.2f}x, fwd cached "
                  f"{r[1]:.2f}x | {rc[1]:.2f}x, fwd+bwd {r[2]:.2f}x | {rc[2]:.2f}x "
                  f"(<1 = torch faster; spconv on CPU runs single-threaded for correctness)")


def plausible_v4_occupancy(coarse_shape=(100, 100, 8), coarse_cells: int = 11098, ground: float = 0.37,
                           seed: int = 0) -> torch.Tensor:
    """(2X, 2Y, 2Z) bool V4 query mask: the 2x2x2 children of a plausible occupied V3 grid.

    V3 occupancy: a patchy ground layer (z = 0, smoothed noise thresholded to a ``ground`` fraction of
    the columns) plus boxes (1-4 cells wide, 1 to Z-1 high, standing on the ground) until
    ``coarse_cells`` cells are occupied. The defaults reproduce the real Occ3D fixture's any-child V4 set
    (88,784 sites, 18.6 active 3x3x3 taps per site; this gives ~89.2k and 18.7).
    """
    g = torch.Generator().manual_seed(seed)
    x_dim, y_dim, z_dim = coarse_shape
    occ = torch.zeros(coarse_shape, dtype=torch.bool)
    noise = torch.rand(1, 1, x_dim, y_dim, generator=g)
    smooth = torch.nn.functional.avg_pool2d(torch.nn.functional.pad(noise, (3, 3, 3, 3), mode="circular"),
                                            7, stride=1)[0, 0]  # (X, Y)
    occ[:, :, 0] = smooth > smooth.flatten().kthvalue(int((1 - ground) * x_dim * y_dim)).values
    while int(occ.sum()) < coarse_cells:
        cx, cy = torch.randint(0, x_dim, (2,), generator=g).tolist()
        sx, sy = torch.randint(1, 5, (2,), generator=g).tolist()
        sz = int(torch.randint(1, z_dim, (1,), generator=g))
        occ[cx:cx + sx, cy:cy + sy, 1:1 + sz] = True
    return _up(occ)


def isolated_blocks(n_blocks: int, coarse_shape=(100, 100, 8), seed: int = 0) -> torch.Tensor:
    """(2X, 2Y, 2Z) bool: the children of ``n_blocks`` uniformly random V3 cells (mostly isolated 2x2x2
    blocks: the sparsest set a coarse-to-fine level can select, ~8.5 active taps per site)."""
    g = torch.Generator().manual_seed(seed)
    occ = torch.zeros(coarse_shape, dtype=torch.bool)
    occ.view(-1)[torch.randperm(occ.numel(), generator=g)[:n_blocks]] = True
    return _up(occ)


def occ3d_v4_occupancy(labels_path: str, free_class: int = 17) -> torch.Tensor:
    """(200, 200, 16) bool: the any-child V4 query set of a real Occ3D ``labels.npz`` (children of every
    V3 cell with an occupied child)."""
    import numpy as np

    sem = torch.from_numpy(np.load(labels_path)["semantics"].astype("int64"))  # (200, 200, 16)
    return _up(_down(sem != free_class))


def _up(mask: torch.Tensor) -> torch.Tensor:
    """(X, Y, Z) -> (2X, 2Y, 2Z): every cell's 2x2x2 children."""
    return mask.repeat_interleave(2, 0).repeat_interleave(2, 1).repeat_interleave(2, 2)


def _down(mask: torch.Tensor) -> torch.Tensor:
    """(X, Y, Z) -> (X/2, Y/2, Z/2): a cell is set when any of its 8 children is."""
    x_dim, y_dim, z_dim = mask.shape
    return mask.view(x_dim // 2, 2, y_dim // 2, 2, z_dim // 2, 2).any(5).any(3).any(1)


def _compare_algorithms(name: str, mask: torch.Tensor, c: int, device: torch.device, dtype: torch.dtype,
                        repeats: int, modes=("fwd", "fwd+bwd")) -> dict:
    """Times rulebook vs gather_gemm on the sites of ``mask`` (batch 1), C -> C; prints a block."""
    xyz = mask.nonzero()
    idx = torch.cat([torch.zeros(len(xyz), 1, dtype=torch.long), xyz], 1).to(device)
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(len(idx), c, generator=g).to(device, dtype)
    weight = (torch.randn(c, 3, 3, 3, c, generator=g) / math.sqrt(27 * c)).to(device, dtype)
    voxels = SparseVoxels(feats, idx, tuple(mask.shape), 1, check=False)
    t_book = timeit(lambda: build_subm_rulebook(voxels, 3), device=device, repeats=repeats)
    book = build_subm_rulebook(voxels, 3)
    t_nbr = timeit(lambda: (setattr(book, "_neighbours", None), book.neighbours()), device=device, repeats=repeats)
    voxels._cache[("torch_rulebook", (3, 3, 3), "auto")] = book
    taps = book.num_pairs / max(1, len(idx)) + 1
    print(f"  {name}: {len(idx)} sites, {taps:.1f} active taps per site (fill {taps / 27:.2f}), C={c}, auto picks "
          f"{choose_torch_algorithm(book, c, c)}; rulebook build {t_book}, neighbour table from it {t_nbr}")
    gf = feats.clone().requires_grad_(True)
    gw = weight.clone().requires_grad_(True)

    def fwd(alg):
        with torch.no_grad():
            subm_conv3d_torch(voxels, weight, algorithm=alg)

    def fwd_bwd(alg):
        subm_conv3d_torch(voxels.replace_features(gf), gw, algorithm=alg).sum().backward()
        gf.grad = gw.grad = None

    results = {}
    for mode in modes:
        fn = fwd if mode == "fwd" else fwd_bwd
        book_t, gemm_t = timeit_alternating([lambda: fn("rulebook"), lambda: fn("gather_gemm")], repeats=repeats,
                                            device=device)
        results[mode] = (book_t, gemm_t)
        print(f"    {mode:8s} rulebook {book_t} | gather_gemm {gemm_t} | rulebook/gather_gemm wall "
              f"{book_t / gemm_t:.2f}x, cpu {book_t.cpu / max(gemm_t.cpu, 1e-9):.2f}x", flush=True)
    return results


def bench_subm_paths(device: torch.device, quick: bool, labels: str | None = None,
                     dtype: torch.dtype = torch.float32) -> dict:
    """Rulebook vs gather-GEMM torch algorithms; returns {(case, C, mode): (rulebook, gather_gemm)} Timings."""
    repeats = 1 if quick else 3
    nus = occ3d_v4_occupancy(labels) if labels else plausible_v4_occupancy()
    source = "Occ3D labels" if labels else "plausible scene"
    cases = [("demo V4 64x64x8 (all sites)", torch.ones(64, 64, 8, dtype=torch.bool)),
             (f"nuScenes V4 200x200x16 ({source})", nus),
             ("sparse end: 2,500 isolated 2x2x2 blocks in 200x200x16", isolated_blocks(2500))]
    print(f"\n[SubMConv3d torch algorithms] 3x3x3, C -> C, {str(dtype).replace('torch.', '')}, {device}, "
          f"threads={torch.get_num_threads()}, median of {repeats}")
    results = {}
    for name, mask in cases:
        for c in (32, 128):
            for mode, pair in _compare_algorithms(name, mask, c, device, dtype, repeats).items():
                results[(name, c, mode)] = pair
    # the model's sparse levels at their widths (what "auto" decides on): demo (synthetic preset, saturated
    # selection) V2-V4 = 16x16x2 / 32x32x4 / 64x64x8 at 64 / 48 / 32 channels; nuScenes V2-V4 (any-child
    # sets of the scene's coarser occupancies) at the default 256 / 128 / 64
    occ3 = _down(nus)
    levels = [("demo V2 16x16x2 (all sites)", torch.ones(16, 16, 2, dtype=torch.bool), 64),
              ("demo V3 32x32x4 (all sites)", torch.ones(32, 32, 4, dtype=torch.bool), 48),
              (f"nuScenes V2 50x50x4 ({source})", _up(_down(_down(occ3))), 256),
              (f"nuScenes V3 100x100x8 ({source})", _up(_down(occ3)), 128),
              (f"nuScenes V4 200x200x16 ({source})", nus, 64)]
    print("  the model's sparse levels at their embed dims (fwd+bwd):")
    for name, mask, c in levels:
        for mode, pair in _compare_algorithms(name, mask, c, device, dtype, repeats, modes=("fwd+bwd",)).items():
            results[(name, c, mode)] = pair
    return results


def bench_sca(device: torch.device, quick: bool, dtype: torch.dtype = torch.float32) -> dict:
    """SpatialCrossAttention at nuScenes V4 (98k queries, 64 ch, 8 heads x 4 points, 6 cameras of 120x200,
    the camera loads of the real keyframe: 5.4k-24k visible pairs, 10 % of queries seen by two cameras):
    the padded (B·N, max visible) batch vs the unpadded camera mosaic, forward (no grad) and forward+backward,
    timed alternately. ``dtype`` bfloat16 = under CPU/CUDA autocast."""
    from hybridocc.model.transformer import RebatchPlan, SpatialCrossAttention

    torch.manual_seed(0)
    m, n, dim, hw = (20000, 6, 64, (60, 100)) if quick else (98000, 6, 64, (120, 200))
    sca = SpatialCrossAttention(dim, num_heads=8, num_levels=1, num_points=4, dropout=0.0).to(device)
    load = torch.tensor([5430, 21575, 19341, 22048, 24026, 15632], dtype=torch.float)
    primary = torch.multinomial(load / load.sum(), m, replacement=True).sort().values  # neighbours share a camera
    visible = torch.zeros(m, n, dtype=torch.bool)
    visible[torch.arange(m), primary] = True
    second = torch.rand(m) < 0.1
    visible[torch.arange(m)[second], (primary[second] + 1) % n] = True
    qbatch = torch.zeros(m, dtype=torch.long, device=device)
    plan = RebatchPlan.build(qbatch, torch.rand(m, n, 2).to(device), visible.to(device), n, 1)
    query = torch.randn(m, dim, device=device, requires_grad=True)
    value = torch.randn(1, n, hw[0] * hw[1], dim, device=device, requires_grad=True)
    fill = float(plan.pad_mask.float().mean())
    print(f"\n[sca] {m} queries, {int(plan.pad_mask.sum())} visible pairs, padded batch {tuple(plan.padded.shape)} "
          f"({fill:.0%} real), {hw[0]}x{hw[1]} maps, {dtype}")
    autocast = dtype != torch.float32

    def run(packed: bool, backward: bool):
        def fn():
            sca.packed = packed
            with torch.autocast(device.type, dtype=dtype, enabled=autocast), torch.set_grad_enabled(backward):
                out = sca(query, qbatch, None, None, value, (hw,), 1, plan=plan)
            if backward:
                out.float().square().mean().backward()
        return fn

    results = {}
    for mode, backward in (("forward", False), ("forward+backward", True)):
        padded, packed = timeit_alternating([run(False, backward), run(True, backward)], repeats=3 if quick else 5,
                                            device=device)
        results[mode] = (padded, packed)
        print(f"  {mode:17s} padded {padded}  packed {packed}  packed/padded {packed / padded:.2f}")
    sca.packed = True
    return results


def bench_rayiou(device: torch.device, quick: bool, labels: str | None = None) -> float:
    """Seconds per sample of RayIoU on the Occ3D grid with 8 origins (see the module docstring)."""
    import numpy as np

    from hybridocc.metrics.rayiou import RayIoUMetric

    if labels:
        gt = torch.from_numpy(np.load(labels)["semantics"].astype(np.int64))
        source = labels
    else:
        occ = plausible_v4_occupancy()
        gt = torch.where(occ, 15, 17)
        gt[:, :, 0:2][occ[:, :, 0:2]] = 11  # the ground layer: driveable surface
        source = "a generated plausible scene"
    pred = torch.full_like(gt, 17)
    pred[1:] = gt[:-1]
    origins = torch.tensor([[0.9858 + x, 0.0, 1.8402] for x in np.linspace(-17.5, 17.5, 8)], dtype=torch.float64)
    metric = RayIoUMetric()
    gt, pred = gt.to(device), pred.to(device)
    t = timeit(lambda: metric.update(pred, gt, origins), device=device, repeats=1 if quick else 3)
    rays = metric.num_rays // (2 if quick else 4)
    print(f"rayiou: Occ3D grid 200x200x16, 8 origins x {metric.dirs.shape[0]} rays ({rays} scored), {source}: "
          f"{t} per sample; RayIoU {metric.compute()['rayiou']:.4f}")
    return float(t)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="smaller sizes, fewer repeats")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--only", choices=["msda", "subm", "subm_paths", "sca", "rayiou"], default=None)
    parser.add_argument("--labels", default=None, help="a real Occ3D labels.npz for the nuScenes V4 sites of "
                                                       "subm_paths and the scene of rayiou (default: a generated "
                                                       "plausible scene)")
    parser.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32",
                        help="features and weight dtype of subm_paths; sca: bfloat16 = under autocast")
    args = parser.parse_args()
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, device {device}, threads {torch.get_num_threads()}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}")
    if args.only in (None, "msda"):
        bench_msda(device, args.quick)
    if args.only in (None, "subm"):
        bench_subm(device, args.quick)
    if args.only in (None, "subm_paths"):
        bench_subm_paths(device, args.quick, args.labels, getattr(torch, args.dtype))
    if args.only in (None, "sca"):
        bench_sca(device, args.quick, getattr(torch, args.dtype))
    if args.only in (None, "rayiou"):
        bench_rayiou(device, args.quick, args.labels)


if __name__ == "__main__":
    main()
