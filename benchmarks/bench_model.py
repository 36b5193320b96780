"""Model benchmark: HybridOcc vs the SurroundOcc baseline, per component, on the REAL nuScenes keyframe,
with the query counts of a trained model (not the saturated caps of random weights).

One subprocess per configuration (so peak RSS is its own). Inside it: one warm-up forward (which also
calibrates the NeRF field, below), then ``--repeats`` timed forwards in the same process; every reported
number is the median over those repeats. Components are timed by wrapping the encoder (backbone + FPN),
each Transformer level and each call of the implicit (NeRF) branch; "other" is the rest of the forward.
Peak RSS is Linux's VmHWM, reset before each forward (/proc/self/clear_refs = 5): it includes the
weights and the process itself. Prints ratios side by side, never asserts; writes the results to
benchmarks/results/bench_model.json (``--json PATH``: there instead), which the next run overwrites.

Calibration (``--calibrate gt``, the default), so that the sparse levels see the queries of a trained
model on a nuScenes frame:

- Explicit proposals: the empty logit of every level head is offset by -/+30 where the real Occ3D
  fixture frame (``labels.npz``, 6.1 % of its 200x200x16 voxels occupied) is occupied / free at that
  level (any-child occupancy pyramid). The heads then act as a perfect trained head on that frame, and
  the explicit proposals are the children of its occupied voxels: 5,632 / 23,760 / 88,784 at V2 / V3 /
  V4. The occupancy pattern is the Occ3D frame's, laid on the keyframe's grid (both are 200x200x16;
  the keyframe itself has no occupancy ground truth).
- Uncertain band (``gt``, not ``gt-binary``): a trained head is not binary. Next to its occupied voxels it
  leaves some at an occupancy between θ_cand and θ (queries of neither branch unless the field proposes
  them, but candidates of ``model.nerf.proposals=fast``). The demo's trained checkpoints (3 seeds, 40
  val scenes) have, per occupied voxel, 0.07 / 0.20 / 0.48 such voxels at V1 / V2 / V3 (the guides of V2 /
  V3 / V4), 73-100 % of them next to an occupied one: :data:`UNCERTAIN_RATIO`. So at level l that many
  times the occupied count of free voxels next to the occupied set (26-neighbourhood, a seeded pick)
  get occupancy 0.3 (the empty logit set to log(7/3) above the log-sum-exp of the class logits). The
  explicit proposals stay those of the frame. ``gt-binary`` (a binary head's query counts) leaves the
  band out: a coarse-candidate proposal then searches only the
  ring its dilation adds.
- Implicit proposals: the density shift of each level's NeRF field (sigma = softplus(raw - shift)) is
  set from the warm-up forward so that as many voxels as the frame has occupied at that level (2,970 /
  11,098 / 39,092 at V2 / V3 / V4) reach occupancy >= θ: a field trained by the voxel BCE proposes about
  as many voxels as are occupied. Its random weights put them anywhere, so the implicit-only count
  (proposals outside the explicit set) is an upper bound of a trained field's. The warm-up counts them
  over every voxel (the branch's ``skip_explicit`` off); the timed forwards use the config's
  ``model.nerf.proposals`` (fast skips O_exp), which leaves the implicit-only proposals as they are and only
  skips the evaluations at O_exp.

``--calibrate none``: the random weights as they are (the saturated counts of an untrained model).

    python benchmarks/bench_model.py                                     # 4 configs, fp32, nuScenes scale
    python benchmarks/bench_model.py --precision bf16 --json out_bf16.json   # bf16 autocast + channels_last
    python benchmarks/bench_model.py --train --repeats 1                  # one training step per config
    python benchmarks/bench_model.py --quick --repeats 1 --only no-nerf   # a small input (6 x 256 x 704)
    python benchmarks/bench_model.py --device cuda --train --repeats 1    # on a GPU: + peak GPU memory

``--device cuda``: model and batch on the GPU, every timer synchronises the device first, and each result
also holds ``peak_gpu_gib`` (torch.cuda.max_memory_allocated over the timed forwards / steps).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from harness import clock, median, result_path, shown, write_result

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / ".." / "shared" / "fixtures"
KEYFRAME = FIXTURES / "mmdetection3d" / "demo" / "data" / "nuscenes"
OCC3D_LABELS = FIXTURES / "occ3d_cvpr2023" / "data" / "29796060110c4163b07f06eff4af0753" / "labels.npz"

CONFIGS: dict[str, tuple[str, list[str]]] = {
    "hybridocc-resnet": ("nuscenes", []),
    "hybridocc-tiny": ("nuscenes", ["model.nerf.field=tiny", "model.nerf.width=64", "model.nerf.num_blocks=2"]),
    "no-nerf": ("nuscenes", ["model.nerf.enabled=false"]),
    "surroundocc": ("surroundocc", []),
}
"""Benchmark name -> (preset, --set overrides)."""

PRECISIONS = ("fp32", "bf16")
QUICK_HW = (256, 704)
HEAD_OFFSET = 30.0
"""Empty-logit offset of the GT-driven heads: p_empty ~ 1 - 1e-12 (free) or ~ 1e-12 (occupied)."""
UNCERTAIN_RATIO = (0.07, 0.20, 0.48, 0.0)
"""Per level V1..V4: voxels at occupancy in [θ_cand, θ) per occupied voxel of a trained head (module
docstring; the finest level guides nothing and stays binary)."""
UNCERTAIN_OCCUPANCY = 0.3
CALIBRATIONS = ("gt", "gt-binary", "none")


# ----------------------------------------------------------------------------------------- memory
def _vm(key: str) -> float:
    """A /proc/self/status entry (VmHWM, VmRSS) in GiB."""
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) / 1024 / 1024
    return float("nan")


def cpu_ticks() -> tuple[int, int]:
    """(steal, total) jiffies of all CPUs from /proc/stat ((0, 0) where there is none): on a VM, steal is the
    time the hypervisor gave this machine's CPUs to someone else, which slows every config of a run unevenly."""
    try:
        with open("/proc/stat") as fh:
            vals = [int(v) for v in fh.readline().split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    return (vals[7] if len(vals) > 7 else 0), sum(vals[:8])


def steal_share(before: tuple[int, int], after: tuple[int, int]) -> float:
    """Share of the CPU time between two ``cpu_ticks`` readings that was stolen (0 where unknown)."""
    total = after[1] - before[1]
    return (after[0] - before[0]) / total if total > 0 else 0.0


def _reset_peak() -> None:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


# ------------------------------------------------------------------------------------ calibration
def occupancy_pyramid(labels_npz: str | os.PathLike, shape: tuple[int, int, int], num_levels: int = 4):
    """The real Occ3D frame's occupancy (semantics != free) as a pyramid V1..V4 of (1, X, Y, Z) bool:
    a coarse voxel is occupied when any of its children is. ``shape``: the finest grid (must equal the
    file's 200x200x16)."""
    import numpy as np
    import torch

    from hybridocc.data.formats.occ3d import OCC3D_FREE, read_occ3d_npz

    occ = read_occ3d_npz(labels_npz).semantics != OCC3D_FREE
    if tuple(occ.shape) != tuple(shape):
        raise ValueError(f"{labels_npz}: the occupancy is {occ.shape}, the benchmark grid is {tuple(shape)}")
    fine = torch.from_numpy(np.ascontiguousarray(occ))[None]  # (1, X, Y, Z)
    out = []
    for l in range(num_levels):
        f = 2 ** (num_levels - 1 - l)
        x, y, z = (s // f for s in shape)
        out.append(fine.reshape(1, x, f, y, f, z, f).any(6).any(4).any(2))  # (1, X/f, Y/f, Z/f)
    return out


def explicit_targets(pyramid) -> list[int]:
    """Explicit proposals a perfect head gives at V1..V4: 0 at V1, 8 x occupied coarse voxels after."""
    return [0] + [8 * int(p.sum()) for p in pyramid[:-1]]


def uncertain_band(occupied, ratio: float, seed: int = 0):
    """(1, X, Y, Z) bool occupied -> (1, X, Y, Z) bool: round(ratio * occupied count) free voxels next to
    the occupied set (26-neighbourhood), a seeded pick among them (all of them when there are fewer)."""
    import torch
    import torch.nn.functional as F

    ring = (F.max_pool3d(occupied[:, None].float(), 3, 1, 1)[:, 0] > 0) & ~occupied
    out = torch.zeros_like(occupied)
    n = min(int(round(ratio * int(occupied.sum()))), int(ring.sum()))
    if n > 0:
        idx = ring.flatten().nonzero()[:, 0]
        pick = idx[torch.randperm(idx.numel(), generator=torch.Generator().manual_seed(seed))[:n]]
        out.view(-1)[pick] = True
    return out


def gt_head(level_module, occupied, uncertain=None):
    """Wrap a TransformerLevel so its empty logit follows ``occupied`` (1, X, Y, Z) bool, with occupancy
    :data:`UNCERTAIN_OCCUPANCY` at ``uncertain`` (1, X, Y, Z) bool or None (module docstring)."""
    import torch

    orig = level_module.forward
    unc_logit = math.log((1.0 - UNCERTAIN_OCCUPANCY) / UNCERTAIN_OCCUPANCY)

    def forward(feats, qs, views, prev=None, **kwargs):
        feat, logits = orig(feats, qs, views, prev, **kwargs)
        if logits is None or qs.size == 0:
            return feat, logits

        def at_queries(mask):  # (1, X, Y, Z) -> (M,)
            return qs.gather_dense(mask.to(logits.device).expand(qs.batch_size, *mask.shape[1:]))

        occ = at_queries(occupied)
        offset = torch.where(occ, -HEAD_OFFSET, HEAD_OFFSET).to(logits.dtype)
        empty = logits[:, :1] + offset[:, None]
        if uncertain is not None:
            # p_empty = e / (e + sum others) = 1 - UNCERTAIN_OCCUPANCY
            band = (torch.logsumexp(logits[:, 1:].float(), dim=1, keepdim=True) + unc_logit).to(logits.dtype)
            empty = torch.where(at_queries(uncertain)[:, None], band, empty)
        return feat, torch.cat([empty, logits[:, 1:]], dim=1)

    level_module.forward = forward


def _softplus_inv(y):
    """softplus^-1 for y > 0: log(expm1(y)), stable for small and large y (tensor or float)."""
    import torch

    y = torch.as_tensor(y, dtype=torch.float64)
    return torch.where(y > 20, y, torch.log(torch.expm1(y.clamp_min(1e-300))))


class FieldCalibration:
    """Set each NeRF field's density shift so that level l proposes ``targets[l]`` voxels (module docstring).

    While ``recording`` (the warm-up forward), every field returns sigma' = scale * softplus(raw): monotone
    in raw and far from saturating 1 - exp(-sigma * s), so the proposal volume of each level gives back
    raw_max(v) = max over cameras of raw at voxel v exactly. Then shift_l is chosen so that
    softplus(raw_max - shift_l) * s_l >= -log(1 - θ) holds for the ``targets[l]`` largest raw_max.
    """

    SCALE = 1e-4

    def __init__(self, branch, grids, threshold: float, targets: dict[int, int]):
        self.branch, self.grids, self.threshold, self.targets = branch, grids, float(threshold), dict(targets)
        self.shifts: dict[int, float] = {}
        self._skip: bool | None = None  # the branch's skip_explicit while record() has it switched off
        for f in branch.fields:
            if not (hasattr(f, "raw") and hasattr(f, "density_shift")):
                raise ValueError(f"--calibrate gt: the NeRF field {type(f).__name__} has no raw()/density_shift")

    def record(self) -> None:
        import torch.nn.functional as F

        # the count is over every voxel, as a field that never skips O_exp would propose; skip_explicit
        # (restored in apply) then only leaves out evaluations, not implicit-only proposals
        self._skip = bool(getattr(self.branch, "skip_explicit", False))
        self.branch.skip_explicit = False
        for f in self.branch.fields:
            f.forward = (lambda fld: (lambda feat, enc: F.softplus(fld.raw(feat, enc).float()) * self.SCALE))(f)

    def apply(self, levels) -> dict:
        """levels: the warm-up forward's LevelOutputs (their ``implicit`` volumes) -> the chosen shifts."""
        import torch

        for f in self.branch.fields:
            del f.forward  # back to the class's forward
        if self._skip is not None:
            self.branch.skip_explicit, self._skip = self._skip, None
        chosen: dict[int, float] = {}
        for level_id in self.branch.level_ids:
            occ = levels[level_id].implicit
            if occ is None:
                continue
            s = float(sum(self.grids[level_id].voxel_size) / 3.0)
            y = -torch.log1p(-occ.double().clamp(max=1 - 1e-12)) / (self.SCALE * s)  # softplus(raw_max)
            raw = torch.where(y > 0, _softplus_inv(y), torch.full_like(y, -math.inf)).flatten()
            k = min(max(1, self.targets[level_id]), int(torch.isfinite(raw).sum()))
            kth = float(raw.topk(k).values[-1])
            need = float(_softplus_inv(-math.log1p(-self.threshold) / s))  # raw - shift at occupancy θ
            # just below the k-th value: the k largest pass (bf16 rounding may move a few across)
            chosen[level_id] = kth - need - 1e-6
        for idx, f in enumerate(self.branch.fields):
            ids = [lid for i, lid in enumerate(self.branch.level_ids) if (0 if self.branch.shared_field else i) == idx]
            vals = [chosen[l] for l in ids if l in chosen]
            if vals:
                f.density_shift = vals[-1]  # a shared field takes the finest level's shift
        self.shifts = {f"V{l + 1}": v for l, v in chosen.items()}
        return self.shifts


# -------------------------------------------------------------------------------------- the child
def _build(name: str, precision: str, quick: bool, extra: list[str], train: bool):
    import torch

    from hybridocc.config import load_config
    from hybridocc.data.batch import collate
    from hybridocc.data.datasets import NuScenesOccDataset
    from hybridocc.model.build import build_model, input_pad_divisor

    preset, overrides = CONFIGS[name]
    overrides = list(overrides)
    if quick:
        overrides.append(f"data.image_hw=[{QUICK_HW[0]}, {QUICK_HW[1]}]")
    if precision == "bf16":
        overrides.append("runtime.channels_last=true")
    overrides += extra
    cfg = load_config(preset, overrides=overrides)
    pkl = next(KEYFRAME.glob("*.pkl"))
    d = cfg.data
    ds = NuScenesOccDataset(pkl, str(KEYFRAME), tuple(d.grid.shape), d.num_classes, tuple(d.cameras), d.image_hw,
                            input_pad_divisor(cfg), tuple(d.mean), tuple(d.std), d.to_rgb, False, d.depth_max,
                            load_gt=False, load_lidar=train)
    sample = ds[0]
    if train:  # the Occ3D frame's labels as the keyframe's ground truth (17 classes: 'others' ignored)
        import dataclasses

        import numpy as np

        from hybridocc.data.formats.occ3d import read_occ3d_npz

        sem = read_occ3d_npz(OCC3D_LABELS).semantics.astype(np.int64)
        lab = np.where(sem == 17, 0, np.where(sem == 0, 255, sem))
        sample = dataclasses.replace(sample, voxels=torch.from_numpy(lab))
    batch = collate([sample])
    torch.manual_seed(0)
    model = build_model(cfg)
    return cfg, model, batch


def _wrap_timers(model, timings: dict[str, float], device="cpu") -> None:
    def wrap(obj, key_of):
        fn = obj.forward

        def timed(*a, **k):
            t0 = clock(device)
            out = fn(*a, **k)
            t1 = clock(device)
            key = key_of(*a)
            timings[key] = timings.get(key, 0.0) + t1 - t0
            return out

        obj.forward = timed

    wrap(model.encoder, lambda *a: "backbone+fpn")
    if getattr(model, "transformer", None) is not None:
        for i, lv in enumerate(model.transformer):
            wrap(lv, (lambda i: lambda *a: f"transformer_V{i + 1}")(i))
    if getattr(model, "branch", None) is not None:
        wrap(model.branch, lambda level, *a: f"nerf_V{level + 1}")
    if hasattr(model, "volume"):
        wrap(model.volume, lambda *a: "surroundocc_volume")


def _propose_probe(model):
    """bench_candidates.ProposeProbe on ``model`` (field evaluations of ``propose`` per level and forward),
    None without a NeRF branch. bench_candidates is loaded from its file: benchmarks/ is not a package."""
    if getattr(model, "branch", None) is None:
        return None
    import importlib.util

    name = "bench_candidates"
    mod = sys.modules.get(name)
    if mod is None:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod  # its dataclass resolves its annotations through it
        spec.loader.exec_module(mod)
    return mod.ProposeProbe(model)


def _field_points(probe, model, num_levels: int) -> list[int]:
    """The last forward's field evaluations (points x cameras, per sample) per level V1..V4, 0 where none."""
    out = [0] * num_levels
    if probe is not None and probe.level_points:
        for i, level in enumerate(model.branch.level_ids):
            out[level] = int(probe.level_points[-1][i])
    return out


def _proposals(out) -> dict:
    """Proposal counts per level V1..V4 (0 where a level has none) and the selected query counts."""
    ex = [0 if lv.stats is None else lv.stats.explicit for lv in out.levels]
    im = [0 if lv.stats is None else lv.stats.implicit for lv in out.levels]
    sel = [None if lv.queries is None else lv.queries.size for lv in out.levels]
    imp_only = [0 if lv.explicit is None or lv.implicit is None
                else int(((lv.implicit >= _THRESHOLD[0]) & ~lv.explicit).sum()) for lv in out.levels]
    return {"explicit": ex, "implicit": im, "implicit_only": imp_only, "selected": sel}


_THRESHOLD = [0.5]


def _reset_gpu_peak(device) -> None:
    if device.type == "cuda":
        import torch

        torch.cuda.reset_peak_memory_stats(device)


def _gpu_peak(device) -> float:
    """Peak GPU memory allocated since the last reset, GiB (nan on the CPU)."""
    if device.type != "cuda":
        return float("nan")
    import torch

    return torch.cuda.max_memory_allocated(device) / 2**30


def child(name: str, precision: str, quick: bool, repeats: int, threads: int, extra: list[str],
          calibrate: str, train: bool, warmup_steps: int = 1, device: str = "cpu") -> dict:
    import torch

    import hybridocc  # noqa: F401  (compat shim before timm / torchvision)

    torch.set_num_threads(threads)
    dev = torch.device(device)
    cfg, model, batch = _build(name, precision, quick, extra, train)
    model, batch = model.to(dev), batch.to(dev)
    params = sum(p.numel() for p in model.parameters())
    grids = model.grids
    _THRESHOLD[0] = float(getattr(model, "threshold", 0.5))
    pyramid = occupancy_pyramid(OCC3D_LABELS, tuple(grids[-1].shape), len(grids))
    calib: dict = {"mode": calibrate}
    field_cal = None
    if calibrate in ("gt", "gt-binary") and getattr(model, "transformer", None) is not None:
        bands = [uncertain_band(p, UNCERTAIN_RATIO[l] if calibrate == "gt" else 0.0, seed=l)
                 for l, p in enumerate(pyramid)]
        for l, lv in enumerate(model.transformer):
            gt_head(lv, pyramid[l], bands[l] if bands[l].any() else None)
        calib["explicit_target"] = explicit_targets(pyramid)
        calib["uncertain"] = [int(b.sum()) for b in bands]
        if getattr(model, "branch", None) is not None:
            targets = {l: int(pyramid[l].sum()) for l in model.branch.level_ids}
            field_cal = FieldCalibration(model.branch, grids, _THRESHOLD[0], targets)
            calib["implicit_target"] = [targets.get(l, 0) for l in range(len(grids))]
    timings: dict[str, float] = {}
    _wrap_timers(model, timings, dev)
    probe = _propose_probe(model)
    autocast = torch.autocast(dev.type, dtype=torch.bfloat16, enabled=precision == "bf16")

    # warm-up (and field calibration) in eval mode, without gradients
    model.eval()
    if field_cal is not None:
        field_cal.record()
    with torch.no_grad(), autocast:
        out = model(batch)
    if field_cal is not None:
        calib["density_shift"] = field_cal.apply(out.levels)

    runs = []
    if train:
        from hybridocc.model.build import build_criterion

        criterion = build_criterion(cfg)
        model.train()
        opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
        for i in range(warmup_steps + repeats):  # the first warmup_steps are not timed
            timings.clear()
            opt.zero_grad(set_to_none=True)
            _reset_peak()
            _reset_gpu_peak(dev)
            ticks = cpu_ticks()
            t0 = clock(dev)
            with autocast:
                out = model(batch)
            t1 = clock(dev)
            loss = criterion(out, batch)["total"].float()
            loss.backward()
            t2 = clock(dev)
            opt.step()
            t3 = clock(dev)
            comps = dict(timings, loss_backward=t2 - t1, optimizer=t3 - t2)
            if i >= warmup_steps:
                runs.append({"step_s": t3 - t0, "forward_s": t1 - t0, "peak": _vm("VmHWM"), "comps": comps,
                             "out": _proposals(out), "steal": steal_share(ticks, cpu_ticks()),
                             "gpu_peak": _gpu_peak(dev)})
    else:
        for _ in range(repeats):
            timings.clear()
            _reset_peak()
            _reset_gpu_peak(dev)
            ticks = cpu_ticks()
            t0 = clock(dev)
            with torch.no_grad(), autocast:
                out = model(batch)
            total = clock(dev) - t0
            runs.append({"forward_s": total, "peak": _vm("VmHWM"), "comps": dict(timings), "out": _proposals(out),
                         "steal": steal_share(ticks, cpu_ticks()), "gpu_peak": _gpu_peak(dev)})

    med = median
    keys = sorted({k for r in runs for k in r["comps"]})
    comps = {k: med([r["comps"].get(k, 0.0) for r in runs]) for k in keys}
    fwd = med([r["forward_s"] for r in runs])
    fwd_parts = [k for k in keys if k not in ("loss_backward", "optimizer")]
    comps["other"] = max(0.0, fwd - sum(comps[k] for k in fwd_parts))
    res = {
        "forward_s": fwd,
        "nerf_s": sum(v for k, v in comps.items() if k.startswith("nerf_")),
        "peak_rss_gib": med([r["peak"] for r in runs]),
        "params": int(params),
        "queries": runs[-1]["out"]["selected"],
        "components": comps,
        "proposals": dict(runs[-1]["out"], field_points=_field_points(probe, model, len(grids))),
        "calibration": calib,
        "repeats": len(runs),
        "cpu_steal": med([r["steal"] for r in runs]),
        "input": list(batch.images.shape),
        "thp_mem_alloc": os.environ.get("THP_MEM_ALLOC_ENABLE", ""),
    }
    if train:
        res["step_s"] = med([r["step_s"] for r in runs])
    if dev.type == "cuda":
        res["device"] = torch.cuda.get_device_name(dev)
        res["peak_gpu_gib"] = max(r["gpu_peak"] for r in runs)
    return res


# ---------------------------------------------------------------------------------------- the parent
ROUND_MEDIANS = ("forward_s", "nerf_s", "step_s", "peak_rss_gib", "cpu_steal")


def merge_rounds(rounds: list[dict]) -> dict:
    """One config's child results of several rounds -> one result: the median over the rounds of each time,
    peak RSS, steal share and component (the rest from the last round), with ``rounds`` and the per-round
    ``round_forward_s`` (``round_step_s`` in training) kept for the record."""
    if len(rounds) == 1:
        return rounds[0]
    med = median
    out = dict(rounds[-1])
    for key in ROUND_MEDIANS:
        vals = [r[key] for r in rounds if key in r]
        if vals:
            out[key] = med(vals)
    keys = sorted({k for r in rounds for k in r["components"]})
    out["components"] = {k: med([r["components"].get(k, 0.0) for r in rounds]) for k in keys}
    out["rounds"] = len(rounds)
    out["round_forward_s"] = [r["forward_s"] for r in rounds]
    if "step_s" in out:
        out["round_step_s"] = [r["step_s"] for r in rounds]
    return out


def run_configs(names, precision: str, quick: bool, repeats: int, threads: int, extra: list[str], calibrate: str,
                train: bool, echo=print, warmup_steps: int = 1, rounds: int = 1, device: str = "cpu") -> dict:
    """Each config in its own subprocess -> {"precision", "configs": {name: result}} (+ "failed"). With
    ``rounds`` > 1 the configs run in turn that many times (A B C D A B C D ...), so that a machine that
    slows down or speeds up during the run (CPU steal on a VM) slows every config alike; each config's
    result is then ``merge_rounds`` of its rounds."""
    per_round: dict[str, list[dict]] = {}
    failed: dict[str, str] = {}
    for r in range(rounds):
        got = _run_round([n for n in names if n not in failed], precision, quick, repeats, threads, extra,
                         calibrate, train, echo, warmup_steps, failed, f" (round {r + 1}/{rounds})" if rounds > 1 else "",
                         device)
        for name, res in got.items():
            per_round.setdefault(name, []).append(res)
    results = {name: merge_rounds(per_round[name]) for name in names if name in per_round and name not in failed}
    if rounds > 1:
        for name, res in results.items():
            echo(f"median of {rounds} rounds: " + _row(name, res, train))
    out = {"precision": precision, "configs": results}
    if train:
        out["mode"] = "train"
    if rounds > 1:
        out["rounds"] = rounds
    if failed:
        out["failed"] = failed
    return out


def _run_round(names, precision, quick, repeats, threads, extra, calibrate, train, echo, warmup_steps, failed,
               label, device: str = "cpu") -> dict:
    results: dict[str, dict] = {}
    for name in names:
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as tmp:
            res_path = tmp.name
        cmd = [sys.executable, str(Path(__file__).resolve()), "--child", name, "--child-out", res_path,
               "--precision", precision, "--repeats", str(repeats), "--threads", str(threads),
               "--calibrate", calibrate, "--warmup-steps", str(warmup_steps)] + (["--quick"] if quick else []) \
            + (["--train"] if train else []) + (["--device", device] if device != "cpu" else [])
        for o in extra:
            cmd += ["--set", o]
        # passive OpenMP waiting (as the Makefile): spinning threads crawl on a shared machine, bf16 kernels most;
        # huge pages for torch's large CPU tensors, as hybridocc/__init__.py sets them (the environment's wins)
        env = {"OMP_WAIT_POLICY": "PASSIVE", "THP_MEM_ALLOC_ENABLE": "1", **os.environ, "OMP_NUM_THREADS": str(threads)}
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        try:
            results[name] = json.loads(Path(res_path).read_text())
        except (OSError, ValueError):
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
            failed[name] = " | ".join(tail) or f"exit code {proc.returncode}"
            echo(f"{name}: failed: {failed[name]}")
            continue
        finally:
            Path(res_path).unlink(missing_ok=True)
        echo(_row(name, results[name], train) + label)
    return results


def _row(name: str, r: dict, train: bool) -> str:
    comps = ", ".join(f"{k} {v:.2f}s" for k, v in r["components"].items())
    p = r["proposals"]
    head = f"step {r['step_s']:.2f}s (forward {r['forward_s']:.2f}s)" if train else f"forward {r['forward_s']:.2f}s"
    return (f"{name:17s} {head}  NeRF {r['nerf_s']:.2f}s  peak RSS {r['peak_rss_gib']:.2f} GiB  "
            f"params {r['params'] / 1e6:.1f}M  CPU steal {100 * r.get('cpu_steal', 0.0):.0f} %\n"
            f"    queries {r['queries']} (explicit {p['explicit']}, "
            f"implicit {p['implicit']}, implicit-only {p['implicit_only']})\n    {comps}")


def ratios(result: dict, base: str = "surroundocc") -> list[str]:
    """Lines 'name / base: time, NeRF share, peak RSS, params' from one run."""
    cfgs = result["configs"]
    if base not in cfgs:
        return []
    b = cfgs[base]
    key = "step_s" if result.get("mode") == "train" else "forward_s"
    lines = []
    for name, r in cfgs.items():
        if name == base:
            continue
        share = r["nerf_s"] / r["forward_s"] if r["forward_s"] else 0.0
        # the same R101-DCN + FPN runs in every config; its time varies most between processes, so the
        # ratio of what the configs do differently is given too: the sum of the other forward components
        # (consistent with the components also when they are medians over rounds)
        rest, base_rest = (sum(v for k, v in x.get("components", {}).items()
                               if k not in ("backbone+fpn", "loss_backward", "optimizer")) for x in (r, b))
        heads = f" (without backbone+fpn {rest / base_rest:.2f}x)" if base_rest > 0 else ""
        lines.append(f"{name:17s} / {base}: time {r[key] / b[key]:.2f}x{heads}, peak RSS "
                     f"{r['peak_rss_gib'] / b['peak_rss_gib']:.2f}x, params {r['params'] / b['params']:.2f}x, "
                     f"NeRF {100 * share:.0f} % of its forward")
    return lines


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", default=str(result_path("bench_model")),
                    help="write {precision, configs: {name: {forward_s, nerf_s, peak_rss_gib, params, queries, "
                         "components, ...}}} here (medians over the repeats; default "
                         "benchmarks/results/bench_model.json)")
    ap.add_argument("--precision", choices=PRECISIONS, default="fp32",
                    help="bf16 = bfloat16 autocast + channels_last backbone")
    ap.add_argument("--only", nargs="+", choices=list(CONFIGS), default=list(CONFIGS), metavar="CONFIG",
                    help=f"configs to run (default all: {' '.join(CONFIGS)})")
    ap.add_argument("--repeats", type=int, default=3, help="timed forwards (or steps) after one warm-up (default 3)")
    ap.add_argument("--rounds", type=int, default=1,
                    help="run the configs in turn this many times, each with --repeats, and take the median "
                         "over the rounds (default 1; more on a machine whose speed drifts, e.g. CPU steal)")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")
    ap.add_argument("--quick", action="store_true", help=f"small input: {QUICK_HW[0]}x{QUICK_HW[1]} images")
    ap.add_argument("--train", action="store_true", help="time training steps (forward + loss + backward + AdamW)")
    ap.add_argument("--warmup-steps", type=int, default=1,
                    help="--train: untimed training steps before the timed ones (default 1; the calibration "
                         "forward always runs first)")
    ap.add_argument("--calibrate", choices=CALIBRATIONS, default="gt",
                    help="gt: query counts of a trained model on the Occ3D frame, with its uncertain band "
                         "(default); gt-binary: without the band (a binary head's query counts); "
                         "none: random weights")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="extra config override for every config (e.g. runtime.checkpoint_backbone=true)")
    ap.add_argument("--device", default="cpu", help="cpu (default) or cuda / cuda:N: model and batch there; "
                                                    "CUDA results add peak_gpu_gib")
    ap.add_argument("--child", choices=list(CONFIGS), help=argparse.SUPPRESS)
    ap.add_argument("--child-out", help=argparse.SUPPRESS)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.repeats < 1 or args.warmup_steps < 0 or args.rounds < 1:
        raise SystemExit(f"--repeats and --rounds: expected >= 1, got {args.repeats}, {args.rounds}; "
                         f"--warmup-steps: expected >= 0, got {args.warmup_steps}")
    if args.child:
        res = child(args.child, args.precision, args.quick, args.repeats, args.threads, args.overrides,
                    args.calibrate, args.train, args.warmup_steps, args.device)
        Path(args.child_out).write_text(json.dumps(res))
        return 0
    for path, what in ((KEYFRAME, "the nuScenes keyframe"), (OCC3D_LABELS, "the Occ3D labels.npz")):
        if not path.exists():
            raise SystemExit(f"{path}: {what} fixture is missing (expected ../shared/fixtures next to the repo)")
    mode = "training step" if args.train else "inference forward"
    scale = "quick " + "x".join(map(str, QUICK_HW)) if args.quick else "nuScenes scale"
    print(f"bench model: {mode}, {args.precision}, {scale}, "
          f"{args.repeats} repeat(s) (median) after 1 calibration/warm-up forward"
          f"{f', {args.rounds} rounds in turn (median over the rounds)' if args.rounds > 1 else ''}"
          f"{f' and {args.warmup_steps} untimed step(s)' if args.train else ''}, {args.threads} threads, "
          f"calibrate={args.calibrate}")
    from hybridocc.ops.precision import describe_machine, machine_info, warn_if_slow_bf16

    machine = machine_info()
    print(f"machine: {describe_machine(machine)}")
    slow_bf16 = warn_if_slow_bf16("--precision bf16", args.device.split(":")[0], args.precision == "bf16",
                                  instead="--precision fp32")
    if slow_bf16:
        print(f"note: {slow_bf16} (the bf16 timings below are this CPU's fallback, not a bf16 speed)")
    result = run_configs(args.only, args.precision, args.quick, args.repeats, args.threads, args.overrides,
                         args.calibrate, args.train, warmup_steps=args.warmup_steps, rounds=args.rounds,
                         device=args.device)
    result["machine"] = machine
    result["device"] = args.device
    if args.precision == "bf16":
        result["bf16_native"] = slow_bf16 is None
    for line in ratios(result):
        print(line)
    write_result(args.json, result)
    print(f"wrote {shown(args.json)}")
    return 1 if result.get("failed") else 0


if __name__ == "__main__":
    sys.exit(main())
