"""NeRF proposal candidates: quality and cost of the coarse candidates (``model.nerf.proposals=fast``'s)
against the paper's evaluation at every voxel, on trained checkpoints, on a dataset split.

For each checkpoint, the model is rebuilt from its stored config (with the ``--set`` overrides) and its NeRF
branch's proposal settings (``NerfBranch``'s constructor arguments, which ``model.nerf.proposals`` sets
together, ``branch.PROPOSAL_MODES``) are switched on the built branch: first ``candidates="all"`` and
``skip_explicit=False`` (the evaluation at every voxel; the paper's with ``--set model.nerf.proposals=paper``,
else in the cameras of the checkpoint's mode), then once per ``--thresholds`` value ``candidates="coarse"``
with that ``candidate_threshold`` (and ``--dilation``, default the mode's; ``skip_explicit=False`` too, unless
``--skip-explicit``: then also without the explicit voxels, as fast), the same weights each time (the settings
change no weight), and evaluated on the split exactly as ``hybridocc eval`` does
(``engine.evaluate.evaluate_model``). Printed per checkpoint and mode: SC IoU, mIoU, the implicit-only
proposals per sample and level (queries that only the NeRF branch proposed), the proposal recall per level, and
the median over the split's samples of the wall time that ``NerfBranch.propose`` takes per sample (all levels
together) and of the number of field evaluations it makes per sample (points x cameras; the
machine-independent cost). The numbers go to benchmarks/results/bench_candidates.json (``--json PATH``: there
instead), which the next run overwrites. A checkpoint without a NeRF branch is evaluated with ``all`` only.

    python benchmarks/bench_candidates.py --checkpoint runs/demo/checkpoints/last.pt --data data/synth \\
        --split val --thresholds 0.05 0.1 0.2

Timing: one process, ``--threads`` torch threads (default: torch's), the propose calls bracketed by
``torch.cuda.synchronize()`` on a GPU. Never asserts; the numbers are for choosing the default.
"""

from __future__ import annotations

import hybridocc  # noqa: F401  (compat shim before timm / torchvision)

import argparse
import dataclasses
import statistics
import sys
from dataclasses import dataclass, field
from types import SimpleNamespace
from pathlib import Path
from typing import Any

import torch

from harness import clock, median, result_path, shown, write_result

MODES_DOC = "all = the paper (every voxel); coarse = children of coarse voxels >= θ_cand, dilated"


@dataclass
class ProposeProbe:
    """Wraps ``model.branch.propose`` (wall time, field evaluations) and ``model.forward`` (per-sample
    bookkeeping) of one loaded model. Per forward: seconds in propose and field points (all levels, and per
    NeRF level in ``level_points``), divided by the batch size, appended to ``seconds`` / ``points``; the
    levels' |O_imp| to ``implicit``."""

    model: Any
    seconds: list[float] = field(default_factory=list)
    points: list[float] = field(default_factory=list)
    level_points: list[list[float]] = field(default_factory=list)
    implicit: list[list[int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        branch, model = self.model.branch, self.model
        device = next(model.parameters()).device
        levels = len(branch.level_ids)
        state = {"s": 0.0, "p": [0] * levels, "level": None}
        propose, evaluate, forward = branch.propose, branch._evaluate, model.forward

        def timed_propose(level_idx, *a, **k):
            t0 = clock(device)
            state["level"] = int(level_idx)
            try:
                out = propose(level_idx, *a, **k)
                t1 = clock(device)
            finally:
                state["level"] = None
            state["s"] += t1 - t0
            return out

        def counted_evaluate(fld, sphere, camera, points):
            if state["level"] is not None:  # inside propose (not the training / diagnostic rays)
                state["p"][state["level"]] += int(points.reshape(-1, 3).shape[0])
            return evaluate(fld, sphere, camera, points)

        def tracked_forward(batch, *a, **k):
            state["s"], state["p"] = 0.0, [0] * levels
            out = forward(batch, *a, **k)
            b = max(int(batch.batch_size), 1)
            self.seconds.append(state["s"] / b)
            self.points.append(sum(state["p"]) / b)
            self.level_points.append([p / b for p in state["p"]])
            self.implicit.append([0 if lv.stats is None else lv.stats.implicit for lv in out.levels])
            return out

        branch.propose, branch._evaluate, model.forward = timed_propose, counted_evaluate, tracked_forward


PROPOSAL_SETTINGS = ("candidates", "candidate_threshold", "candidate_dilation", "skip_explicit", "proposal_views")
"""The NeRF branch's proposal settings (constructor arguments and attributes) that a mode sets."""


def evaluate_mode(checkpoint: str, data: str, split: str, overrides: list[str], device: torch.device,
                  max_samples: int, settings: dict[str, Any]) -> dict[str, Any]:
    """One checkpoint, one candidates setting (``settings``: :data:`PROPOSAL_SETTINGS` to set on the built
    NeRF branch; those not given keep the config's mode) -> metrics, proposal rows and propose cost."""
    from hybridocc.data.datasets import build_dataset
    from hybridocc.engine.distributed import DistInfo
    from hybridocc.engine.evaluate import evaluate_model
    from hybridocc.engine.inference import load_model

    unknown = [k for k in settings if k not in PROPOSAL_SETTINGS]
    if unknown:
        raise ValueError(f"evaluate_mode: {unknown} are not among {PROPOSAL_SETTINGS}")
    model, cfg, ckpt = load_model(checkpoint, overrides, device)
    branch = getattr(model, "branch", None)
    probe = None
    if branch is not None:
        for key, value in settings.items():
            setattr(branch, key, value)
        probe = ProposeProbe(model)
    dataset = build_dataset(cfg, split, data)
    res = evaluate_model(model, dataset, cfg, DistInfo(device=device), progress=False, max_samples=max_samples)
    if branch is not None:
        n = branch
    else:  # no NeRF branch: what the config's mode with these settings would be (the record's fields)
        from hybridocc.model.nerf.branch import PROPOSAL_MODES

        n = SimpleNamespace(**{**dataclasses.asdict(PROPOSAL_MODES[cfg.model.nerf.proposals]), **settings})
    rows = []
    for r in res.get("proposals", []):
        share, q = r.get("implicit_only_share"), r.get("queries_per_sample")
        rows.append({"level": r["level"], "recall": r.get("recall"), "queries_per_sample": q,
                     "implicit_only_per_sample": None if share is None or q is None else share * q})
    out: dict[str, Any] = {
        "mode": n.candidates, "threshold": n.candidate_threshold if n.candidates == "coarse" else None,
        "dilation": n.candidate_dilation if n.candidates == "coarse" else None, "skip_explicit": n.skip_explicit,
        "proposal_views": n.proposal_views,
        "iou": res.get("iou"), "miou": res.get("miou"), "num_samples": res.get("num_samples"),
        "step": int(ckpt.get("step", 0)), "proposals": rows,
    }
    if probe is not None:
        levels = len(probe.implicit[0]) if probe.implicit else 0
        out.update({
            "propose_s_median": median(probe.seconds), "propose_points_median": median(probe.points),
            "propose_points_per_level": {f"V{lid + 1}": median([p[i] for p in probe.level_points])
                                         for i, lid in enumerate(model.branch.level_ids)},
            "propose_s": probe.seconds,
            "implicit_per_sample": [statistics.fmean(s[l] for s in probe.implicit) for l in range(levels)],
        })
    return out


def bench_checkpoint(checkpoint: str, data: str, split: str, thresholds: list[float], dilation: int | None,
                     extra: list[str], device: torch.device, max_samples: int,
                     skip_explicit: bool = False) -> dict[str, Any]:
    base = {"candidates": "all", "skip_explicit": False}
    first = evaluate_mode(checkpoint, data, split, extra, device, max_samples, base)
    modes = [first]
    if "propose_s_median" in first:  # a NeRF branch: the coarse settings
        for theta in thresholds:
            settings = {"candidates": "coarse", "candidate_threshold": float(theta), "skip_explicit": skip_explicit}
            if dilation is not None:
                settings["candidate_dilation"] = int(dilation)
            modes.append(evaluate_mode(checkpoint, data, split, extra, device, max_samples, settings))
    add_relative(modes)
    return {"checkpoint": str(checkpoint), "split": split, "step": first["step"], "modes": modes}


def add_relative(modes: list[dict[str, Any]]) -> None:
    """Each coarse mode gets its propose time / field points as a fraction of all's and its SC IoU / mIoU
    difference to all (the first mode)."""
    base = modes[0]

    def ratio(a, b):
        return None if a is None or not b else a / b

    def delta(a, b):
        return None if a is None or b is None else a - b

    for m in modes[1:]:
        m["propose_s_ratio"] = ratio(m.get("propose_s_median"), base.get("propose_s_median"))
        m["propose_points_ratio"] = ratio(m.get("propose_points_median"), base.get("propose_points_median"))
        m["delta_iou"], m["delta_miou"] = delta(m["iou"], base["iou"]), delta(m["miou"], base["miou"])


def _fmt(v, spec: str = ".4f") -> str:
    return "n/a" if v is None else format(v, spec)


def format_table(result: dict[str, Any]) -> list[str]:
    """Lines: a header per checkpoint, one row per mode (quality, cost relative to all, proposals)."""
    modes = result["modes"]
    base = modes[0]
    lines = [f"checkpoint {result['checkpoint']} (step {result['step']}), split {result['split']}, "
             f"{base['num_samples']} samples"]
    if "propose_s_median" not in base:
        lines.append(f"  all: SC IoU {_fmt(base['iou'])} mIoU {_fmt(base['miou'])} (no NeRF branch: candidates "
                     "do not apply)")
        return lines
    levels = [f"V{r['level']}" for r in base["proposals"]]
    lines.append(f"  {'mode':<22} {'SC IoU':>7} {'mIoU':>7} {'propose ms':>11} {'x all':>6} {'field pts':>10} "
                 f" implicit-only {'/'.join(levels)}   recall {'/'.join(levels)}   field pts {'/'.join(levels)}")
    for m in modes:
        name = "all" if m["mode"] == "all" else f"coarse θ={m['threshold']:g} d={m['dilation']}"
        if m.get("proposal_views", "all") != "all":
            name += f" {m['proposal_views']}"
        t, p = m["propose_s_median"], m["propose_points_median"]
        ratio = 1.0 if m is base else m.get("propose_s_ratio")
        imp = "/".join(_fmt(r["implicit_only_per_sample"], ".0f") for r in m["proposals"])
        rec = "/".join(_fmt(None if r["recall"] is None else 100 * r["recall"], ".1f") for r in m["proposals"])
        per = "/".join(_fmt(v, ".0f") for v in m["propose_points_per_level"].values())
        lines.append(f"  {name:<22} {_fmt(m['iou']):>7} {_fmt(m['miou']):>7} {_fmt(None if t is None else 1e3 * t, '.1f'):>11} "
                     f"{_fmt(ratio, '.2f'):>6} {_fmt(p, '.0f'):>10}  {imp:>18}   {rec} %   {per}")
    return lines


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", nargs="+", required=True, metavar="PATH", help="checkpoints (hybridocc train)")
    ap.add_argument("--data", required=True, help="dataset root (as hybridocc eval --data)")
    ap.add_argument("--split", default="val", help="split to evaluate (default val)")
    ap.add_argument("--thresholds", nargs="+", type=float, default=[0.05, 0.1, 0.2], metavar="THETA",
                    help="θ_cand values of candidates=coarse (default 0.05 0.1 0.2)")
    ap.add_argument("--dilation", type=int, default=None,
                    help="candidate_dilation of coarse (default: that of the checkpoint's model.nerf.proposals mode)")
    ap.add_argument("--skip-explicit", action="store_true",
                    help="coarse modes also skip the explicit voxels (as model.nerf.proposals=fast, the default)")
    ap.add_argument("--max-samples", type=int, default=0, help="evaluate the first N samples only (0 = all)")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0 = torch's default)")
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="extra override for every mode (e.g. eval.bf16=true; model.nerf.proposals=paper: in every camera)")
    ap.add_argument("--json", default=str(result_path("bench_candidates")),
                    help="write {checkpoints: [{checkpoint, split, step, modes: [...]}]} here "
                         "(default benchmarks/results/bench_candidates.json)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    bad = [t for t in args.thresholds if not 0.0 <= t <= 1.0]
    if bad:
        raise SystemExit(f"--thresholds: expected values in [0, 1], got {bad}")
    if args.dilation is not None and args.dilation < 0:
        raise SystemExit(f"--dilation: expected >= 0, got {args.dilation}")
    if args.max_samples < 0:
        raise SystemExit(f"--max-samples: expected >= 0 (0 = all), got {args.max_samples}")
    for ckpt in args.checkpoint:
        if not Path(ckpt).is_file():
            raise SystemExit(f"--checkpoint {ckpt}: no such file")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"bench candidates: {len(args.checkpoint)} checkpoint(s), split {args.split}, θ_cand {args.thresholds}, "
          f"{torch.get_num_threads()} threads, {device} ({MODES_DOC})", flush=True)
    results = []
    for ckpt in args.checkpoint:
        r = bench_checkpoint(ckpt, args.data, args.split, args.thresholds, args.dilation, args.overrides, device,
                             args.max_samples, skip_explicit=args.skip_explicit)
        for line in format_table(r):
            print(line, flush=True)
        results.append(r)
    write_result(args.json, {"device": str(device), "threads": torch.get_num_threads(), "checkpoints": results})
    print(f"wrote {shown(args.json)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
