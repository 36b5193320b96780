"""``hybridocc ablate --table NAME``: the paper's ablation tables (IV, V, VI) re-run on the embedded benchmark.

Every row is a list of ``--set`` overrides on the ``synthetic`` preset (README: ablation switches). Every
(row, seed) is trained under the same budget (``steps`` optimizer steps of ``train.batch_size`` on the same
training scenes) into ``<out>/runs/<run>/seed<k>/`` with the ordinary trainer (``--resume`` machinery: a
killed run continues from its newest checkpoint), then evaluated once on the val scenes (never the
training scenes) and its metrics written to ``result.json`` there; a run with a result is skipped.

Seeds are paired: seed k sets ``train.seed = k`` in every row, i.e. the same data order (the sampler's
shuffle) and the same RNG streams, so row - full differences are taken per seed and their 95 % confidence
interval is mean ± t(0.975, n-1) · sd / sqrt(n) over the n paired seeds.

Rows whose overrides are identical share one run: ``occupancy-aware-32`` (Table V) is the ``full``
configuration (occupancy-aware sampling, 32 points per ray), so it reads ``runs/full``.

Outputs in ``<out>``: ``results.json`` ({"runs": [...], "summary": {...}, "settings": {...}}),
``tables.md`` (ours beside the paper's numbers) and ``table_<iv|v|vi>.png`` (bars with CI whiskers).
"""

from __future__ import annotations

import math
import os
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from hybridocc.fileio import write_bytes, write_json, write_text

PRESET = "synthetic"
FULL = ("model.nerf.field=resnet", "model.nerf.points_per_ray=32", "model.nerf.num_candidates=128")
"""The paper's full model on the synthetic preset: SceneRF ResnetFC field (the preset's 64 wide, 2 blocks),
occupancy-aware sampling of 32 of 128 candidates per ray (the synthetic preset itself uses the tiny field
and 16 of 64)."""
SURROUNDOCC = (
    "model.arch=surroundocc", "model.nerf.enabled=false", "loss.scal=true",
    "model.surroundocc.embed_dims=[64,64,48]", "model.surroundocc.num_layers=[2,1,1]",
    "model.surroundocc.num_points=[4,4,2]", "model.surroundocc.decoder_dims=[64,48,32,32]",
)
"""The SurroundOcc baseline at the synthetic preset's widths (its queries as wide as HybridOcc's levels)."""

ROWS: dict[str, tuple[str, ...]] = {
    "full": FULL,
    "no-nerf": FULL + ("model.nerf.enabled=false",),
    "no-transformer": FULL + ("model.transformer.enabled=false", "model.nerf.sampler=probabilistic"),
    "no-sparse-conv": FULL + ("model.transformer.sparse_conv=false",),
    "hierarchical-64": FULL + ("model.nerf.sampler=hierarchical", "model.nerf.points_per_ray=64"),
    "probabilistic-32": FULL + ("model.nerf.sampler=probabilistic",),
    "occupancy-aware-16": FULL + ("model.nerf.points_per_ray=16",),
    "occupancy-aware-32": FULL,
    "occupancy-aware-64": FULL + ("model.nerf.points_per_ray=64",),
    "tiny-field": FULL + ("model.nerf.field=tiny",),
    "surroundocc": SURROUNDOCC,
}
"""Row name -> overrides on the synthetic preset (later overrides win)."""

TABLES: dict[str, tuple[str, ...]] = {
    "iv": ("no-transformer", "no-nerf", "no-sparse-conv", "full"),
    "v": ("hierarchical-64", "probabilistic-32", "occupancy-aware-16", "occupancy-aware-32", "occupancy-aware-64"),
    "vi": ("surroundocc", "full", "tiny-field"),
}
"""Paper table -> its rows, in the paper's order."""
QUICK = ("full", "no-nerf", "surroundocc")
REFERENCE_ROW = {"iv": "full", "v": "occupancy-aware-32", "vi": "full"}
"""The row each table's differences are taken against (the paper's "Ours")."""

PAPER: dict[str, dict[str, dict[str, Any]]] = {
    "iv": {"no-transformer": {"label": "w.o. Transformer branch", "iou": 28.84, "miou": 15.49},
           "no-nerf": {"label": "w.o. NeRF branch", "iou": 32.19, "miou": 20.61},
           "no-sparse-conv": {"label": "w.o. Sparse convolution", "iou": 32.87, "miou": 21.16},
           "full": {"label": "Ours", "iou": 33.07, "miou": 21.36}},
    "v": {"hierarchical-64": {"label": "Hierarchical volume sampling", "points": 64, "iou": 32.51, "miou": 20.79},
          "probabilistic-32": {"label": "Probabilistic ray sampling", "points": 32, "iou": 32.70, "miou": 20.82},
          "occupancy-aware-16": {"label": "Occupancy-aware ray sampling", "points": 16, "iou": 32.56, "miou": 20.85},
          "occupancy-aware-32": {"label": "Occupancy-aware ray sampling", "points": 32, "iou": 33.07, "miou": 21.36},
          "occupancy-aware-64": {"label": "Occupancy-aware ray sampling", "points": 64, "iou": 33.10, "miou": 21.28}},
    "vi": {"fb-occ": {"label": "FB-Occ(D)", "miou": 20.17, "memory_g": 5.40, "latency_ms": 337},
           "surroundocc": {"label": "SurroundOcc", "miou": 20.30, "memory_g": 5.90, "latency_ms": 413},
           "full": {"label": "HybridOcc(NeRF)", "miou": 21.36, "memory_g": 7.40, "latency_ms": 522},
           "tiny-field": {"label": "HybridOcc(Instant-NGP)", "miou": 21.29, "memory_g": 6.30, "latency_ms": 426}},
}
"""SurroundOcc-nuScenes val numbers of the paper (/work/shared/paper/hybridocc.tex, Tables IV-VI), in %."""

BENCH_NAMES = {"full": "hybridocc-resnet", "tiny-field": "hybridocc-tiny", "surroundocc": "surroundocc"}
"""Table VI row -> config name in ``benchmarks/bench_model.py --json`` output."""

# budget of `make tables` (see README: measured throughput and the reasoning)
DEFAULT_STEPS = 100
DEFAULT_SEEDS = 3
QUICK_STEPS = 100
QUICK_SEEDS = 2
DEFAULT_NUM_TRAIN = 240
DEFAULT_NUM_VAL = 40
DATA_SEED = 14
"""Seed of the benchmark scenes (fixed: every row and seed trains and evaluates on the same scenes)."""

T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
        2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
        2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)
"""Two-sided 95 % Student-t quantiles t(0.975, df) for df = 1..30 (standard tables)."""


def t975(df: int) -> float:
    """t(0.975, df); df > 30 -> the df = 30 value rounded toward the normal 1.96 (conservative: 2.042
    up to df 40, 2.021 up to 60, 2.000 up to 120, then 1.960)."""
    if df < 1:
        raise ValueError(f"t975: df must be >= 1, got {df}")
    if df <= 30:
        return T975[df - 1]
    return 2.042 if df <= 40 else 2.021 if df <= 60 else 2.000 if df <= 120 else 1.960


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """(mean, sample standard deviation with n - 1); std NaN for fewer than 2 values, both NaN for none."""
    v = [float(x) for x in values]
    if not v:
        return math.nan, math.nan
    m = sum(v) / len(v)
    if len(v) < 2:
        return m, math.nan
    return m, math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1))


def paired_ci(row: Sequence[float], ref: Sequence[float]) -> dict[str, Any]:
    """Paired difference row - ref over seeds: {"mean", "std", "n", "ci95": [lo, hi]} (CI NaN for n < 2)."""
    if len(row) != len(ref):
        raise ValueError(f"paired_ci: {len(row)} values vs {len(ref)} reference values; seeds must pair")
    d = [float(a) - float(b) for a, b in zip(row, ref)]
    m, s = mean_std(d)
    n = len(d)
    if n < 2:
        return {"mean": m, "std": s, "n": n, "ci95": [math.nan, math.nan]}
    half = t975(n - 1) * s / math.sqrt(n)
    return {"mean": m, "std": s, "n": n, "ci95": [m - half, m + half]}


# ---------------------------------------------------------------------------------------- planning
@dataclass(frozen=True)
class Settings:
    """One invocation's budget: steps per run, seeds 0..seeds-1, scene counts, folders."""

    table: str
    steps: int
    seeds: int
    num_train: int
    num_val: int
    out: Path
    data: Path
    extra: tuple[str, ...] = ()
    """Overrides added to every row (e.g. a smaller model for the tests); part of each run's identity."""
    bench_json: Path | None = None
    only: tuple[str, ...] = ()
    """Restrict the table to these rows (empty = all of its rows)."""

    def rows(self) -> list[tuple[str, str]]:
        """(table, row) pairs in output order."""
        names = {"all": ("iv", "v", "vi"), "quick": ("quick",)}.get(self.table, (self.table,))
        out = []
        for t in names:
            out += [(t, r) for r in (QUICK if t == "quick" else TABLES[t]) if not self.only or r in self.only]
        if not out:
            raise ValueError(f"--rows {','.join(self.only)}: none of them is a row of table {self.table}")
        return out


def run_name(row: str) -> str:
    """The run folder a row trains in: the first row in ROWS with the same overrides (full for
    occupancy-aware-32)."""
    for name, ov in ROWS.items():
        if ov == ROWS[row]:
            return name
    return row


def row_overrides(settings: Settings, row: str, seed: int) -> list[str]:
    # val_every = steps: no validation before the end (the trainer's final validation is the row's result)
    return [f"train.max_steps={settings.steps}", f"train.seed={seed}", f"train.val_every={settings.steps}",
            f"train.ckpt_every={max(settings.steps // 4, 1)}", "train.log_every=5",
            *ROWS[row], *settings.extra]


# ------------------------------------------------------------------------------------------ running
def git_commit(repo: Path | None = None) -> str:
    """HEAD of the source checkout (+ "-dirty" with uncommitted changes), or "unknown"."""
    repo = repo or Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (head + ("-dirty" if dirty else "")) if head else "unknown"


def ensure_data(settings: Settings, log: Callable[[str], None] = print) -> None:
    """Generate the benchmark into settings.data once (reused when its meta.json matches)."""
    import json

    from hybridocc.synth import SYNTH_VERSION, generate_dataset

    meta = settings.data / "meta.json"
    if meta.is_file():
        m = json.loads(meta.read_text())
        if (m.get("num_train"), m.get("num_val"), m.get("seed"), m.get("version")) == (
                settings.num_train, settings.num_val, DATA_SEED, SYNTH_VERSION):
            log(f"ablate: benchmark {settings.data} already generated ({settings.num_train} train + "
                f"{settings.num_val} val scenes, seed {DATA_SEED}, v{SYNTH_VERSION}); reusing it")
            return
        raise ValueError(f"{meta}: holds another benchmark (num_train {m.get('num_train')}, num_val "
                         f"{m.get('num_val')}, seed {m.get('seed')}, version {m.get('version')}); remove "
                         f"{settings.data} or pass another --out")
    log(f"ablate: generating the benchmark ({settings.num_train} train + {settings.num_val} val scenes) -> "
        f"{settings.data}")
    workers = 2 if settings.num_train + settings.num_val >= 8 else 1  # spawning workers costs seconds
    s = generate_dataset(settings.data, settings.num_train, settings.num_val, DATA_SEED, workers=workers, progress=False)
    log(s.one_line())


def _run_dir(settings: Settings, row: str, seed: int) -> Path:
    return settings.out / "runs" / run_name(row) / f"seed{seed}"


def _read_json(path: Path) -> dict | None:
    import json

    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def run_one(settings: Settings, row: str, seed: int, log: Callable[[str], None] = print) -> dict:
    """Train (or continue) and evaluate one (row, seed); returns its result.json payload."""
    from hybridocc.config import load_config
    from hybridocc.engine.checkpoint import latest_checkpoint
    from hybridocc.engine.trainer import TrainOptions, train

    run_dir = _run_dir(settings, row, seed)
    overrides = row_overrides(settings, row, seed)
    done = _read_json(run_dir / "result.json")
    if done is not None and done.get("overrides") == overrides:
        return done
    cfg = load_config(PRESET, overrides=overrides)
    timing = _read_json(run_dir / "ablate_time.json") or {}
    t0 = time.time()
    res = train(cfg, run_dir, str(settings.data), TrainOptions(resume=latest_checkpoint(run_dir) is not None,
                                                                progress=False))
    train_s = float(timing.get("train_s", 0.0)) + (time.time() - t0)
    write_json(run_dir / "ablate_time.json", {"train_s": train_s})
    if res.status != "finished":  # SIGINT / SIGTERM: the trainer saved a checkpoint; exit code 3
        import signal

        from hybridocc.engine.signals import Interrupted

        raise Interrupted(signal.SIGINT, f"{run_dir}: training interrupted at step {res.step} (checkpoint "
                                         "saved); rerun the same command to continue")
    metrics = res.val_metrics  # the trainer's final validation: the final weights on the whole val split
    if metrics.get("iou") is None:
        from hybridocc.engine.inference import evaluate_checkpoint

        metrics = evaluate_checkpoint(res.last_checkpoint, str(settings.data), "val", progress=False)
    payload = {
        "run": run_name(row), "seed": seed, "overrides": overrides, "steps": int(res.step),
        "batch_size": int(cfg.train.batch_size), "wall_s": train_s,
        "loss_curve": loss_curve(run_dir / "log.jsonl"),
        "samples_per_second": float(res.samples_per_second), "checkpoint": str(res.last_checkpoint),
        "commit": git_commit(), "num_val_samples": int(metrics.get("num_samples", 0)),
        **{k: metrics.get(k) for k in ("iou", "miou", "per_class_iou", "precision", "recall", "visible",
                                       "occluded", "range")},
    }
    write_json(run_dir / "result.json", payload)
    return payload


def loss_curve(log_path: Path, points: int = 20) -> list[list[float]]:
    """[[step, mean training loss over the records since the previous point], ...] from a run's log.jsonl
    (at most ``points`` points): whether the learning curve flattens within the budget."""
    import json

    recs = []
    try:
        with open(log_path) as fh:
            for line in fh:
                try:
                    r = json.loads(line)
                except ValueError:
                    continue
                if r.get("kind") == "train" and isinstance(r.get("total"), (int, float)):
                    recs.append((int(r["step"]), float(r["total"])))
    except OSError:
        return []
    if not recs:
        return []
    size = max(1, math.ceil(len(recs) / points))
    return [[recs[min(i + size, len(recs)) - 1][0], sum(v for _, v in recs[i:i + size]) / len(recs[i:i + size])]
            for i in range(0, len(recs), size)]


def _fmt_s(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m" if seconds >= 3600 else f"{seconds // 60}m{seconds % 60:02d}s"


def run_table(settings: Settings, log: Callable[[str], None] = print) -> dict:
    """Run every pending (row, seed) of settings.table, then write results.json, tables.md and the PNGs."""
    if settings.table not in ("iv", "v", "vi", "quick", "all"):
        raise ValueError(f"--table: expected one of iv, v, vi, quick, all; got {settings.table!r}")
    unknown = [r for r in settings.only if r not in ROWS]
    if unknown:
        raise ValueError(f"--rows: unknown row(s) {unknown}; rows are {', '.join(ROWS)}")
    if settings.steps < 1 or settings.seeds < 1:
        raise ValueError(f"ablate: --steps and --seeds must be >= 1, got {settings.steps}, {settings.seeds}")
    pairs = settings.rows()  # refuses an empty row selection before any work
    settings.out.mkdir(parents=True, exist_ok=True)
    ensure_data(settings, log)
    jobs: list[tuple[str, int]] = []  # unique (run, seed), seed-major so every seed's rows finish together
    for seed in range(settings.seeds):
        for _, row in pairs:
            key = (run_name(row), seed)
            if key not in jobs:
                jobs.append(key)
    done = {k for k in jobs if _finished(settings, k[0], k[1])}
    todo = [k for k in jobs if k not in done]
    log(f"ablate: table {settings.table}: {len(jobs)} runs ({len(done)} finished, {len(todo)} to go), "
        f"{settings.steps} steps each, seeds 0..{settings.seeds - 1} -> {settings.out}")
    results: dict[tuple[str, int], dict] = {}
    spent, t_start = 0.0, time.time()
    for i, (run, seed) in enumerate(jobs):
        if (run, seed) in done:
            results[(run, seed)] = _read_json(_run_dir(settings, run, seed) / "result.json")
            continue
        k = todo.index((run, seed))
        log(f"ablate: [{k + 1}/{len(todo)}] {run} seed {seed} ...")
        t0 = time.time()
        results[(run, seed)] = r = run_one(settings, run, seed, log)
        spent += time.time() - t0
        left = len(todo) - (k + 1)
        eta = spent / (k + 1) * left
        log(f"ablate: [{k + 1}/{len(todo)}] {run} seed {seed}: SC IoU {100 * _num(r['iou']):.2f}  mIoU "
            f"{100 * _num(r['miou']):.2f}  ({_fmt_s(time.time() - t0)}; elapsed {_fmt_s(time.time() - t_start)}, "
            f"ETA {_fmt_s(eta)} for {left} more)")
    payload = collect(settings, pairs, results)
    write_outputs(settings, payload)
    log(f"ablate: wrote {settings.out / 'results.json'}, {settings.out / 'tables.md'} and the table PNGs")
    return payload


def _finished(settings: Settings, run: str, seed: int) -> bool:
    done = _read_json(_run_dir(settings, run, seed) / "result.json")
    return done is not None and done.get("overrides") == row_overrides(settings, run, seed)


def _num(v) -> float:
    return math.nan if v is None else float(v)


# ------------------------------------------------------------------------------------------ outputs
def collect(settings: Settings, pairs: list[tuple[str, str]], results: dict) -> dict:
    runs, summary = [], {}
    for table, row in pairs:
        for seed in range(settings.seeds):
            r = results[(run_name(row), seed)]
            runs.append({"table": table, "row": row, "seed": seed, "iou": r["iou"], "miou": r["miou"],
                         "per_class_iou": r["per_class_iou"], "steps": r["steps"], "wall_s": r["wall_s"],
                         "commit": r["commit"], "run_dir": str(_run_dir(settings, row, seed)),
                         "batch_size": r["batch_size"], "visible": r.get("visible"),
                         "occluded": r.get("occluded"), "range": r.get("range"), "overrides": list(ROWS[row]),
                         "loss_curve": r.get("loss_curve", [])})
    for table in dict.fromkeys(t for t, _ in pairs):
        rows = [r for t, r in pairs if t == table]
        ref = REFERENCE_ROW.get(table, "full")
        ref = ref if ref in rows else rows[0]
        summary[table] = {}
        for row in rows:
            entry: dict[str, Any] = {"reference": ref, "n": settings.seeds}
            for key in ("iou", "miou"):
                vals = [_num(results[(run_name(row), s)][key]) for s in range(settings.seeds)]
                refv = [_num(results[(run_name(ref), s)][key]) for s in range(settings.seeds)]
                m, sd = mean_std(vals)
                entry[key] = {"mean": m, "std": sd, "values": vals, "diff": paired_ci(vals, refv)}
            for key in ("visible", "occluded"):
                vals = [results[(run_name(row), s)].get(key) for s in range(settings.seeds)]
                if all(v is not None for v in vals):
                    entry[key] = {k: dict(zip(("mean", "std"), mean_std([_num(v[k]) for v in vals])))
                                  for k in ("iou", "miou")}
            bands = [results[(run_name(row), s)].get("range") for s in range(settings.seeds)]
            if all(b is not None for b in bands):
                entry["range"] = {name: {k: dict(zip(("mean", "std"), mean_std([_num(b[name][k]) for b in bands])))
                                         for k in ("iou", "miou")} for name in bands[0]}
            curves = [results[(run_name(row), s)].get("loss_curve") or [] for s in range(settings.seeds)]
            if all(curves):
                entry["loss_at"] = {f"{q}%": mean_std([_loss_at(c, q / 100) for c in curves])[0] for q in (25, 50, 75, 100)}
            summary[table][row] = entry
    return {"runs": runs, "summary": summary, "settings": {
        "table": settings.table, "preset": PRESET, "steps": settings.steps, "seeds": list(range(settings.seeds)),
        "num_train": settings.num_train, "num_val": settings.num_val, "data": str(settings.data),
        "data_seed": DATA_SEED, "extra_overrides": list(settings.extra), "rows": {r: list(ROWS[r]) for _, r in pairs},
        "units": "iou / miou / per_class_iou are fractions (SSCMetric); tables.md shows percent"}}


def _loss_at(curve: list, frac: float) -> float:
    """Training loss of the curve point nearest to ``frac`` of its last step."""
    target = frac * curve[-1][0]
    return min(curve, key=lambda p: abs(p[0] - target))[1]


def _bench(settings: Settings) -> dict | None:
    path = settings.bench_json
    if path is None or not Path(path).is_file():
        return None
    data = _read_json(Path(path))
    return data.get("configs") if isinstance(data, dict) else None


def _pct(v: float) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{100 * v:.2f}"


def _pm(e: dict) -> str:
    m, s = e["mean"], e["std"]
    if not math.isfinite(m):
        return "—"
    return f"{100 * m:.2f} ± {100 * s:.2f}" if math.isfinite(s) else f"{100 * m:.2f}"


def _diff(e: dict, is_ref: bool) -> str:
    if is_ref:
        return "(reference)"
    d = e["diff"]
    lo, hi = d["ci95"]
    if not math.isfinite(d["mean"]):
        return "—"
    ci = f" [{100 * lo:+.2f}, {100 * hi:+.2f}]" if math.isfinite(lo) else " [n < 2]"
    return f"{100 * d['mean']:+.2f}{ci}"


def tables_markdown(settings: Settings, payload: dict) -> str:
    s = payload["settings"]
    lines = [f"# The paper's ablations on the synthetic benchmark (`hybridocc ablate --table {settings.table}`)", "",
             f"Each row: preset `{PRESET}` + the row's overrides, {s['steps']} steps of batch "
             f"{payload['runs'][0]['batch_size'] if payload['runs'] else '?'} on the same {s['num_train']} training "
             f"scenes, evaluated on {s['num_val']} val scenes; seeds {s['seeds']} paired (seed = data order + "
             "init). Ours: mean ± std over seeds, in %; Δ: paired difference to the reference row with its 95 % "
             "confidence interval (t distribution over the seeds). Paper: SurroundOcc-nuScenes val, in %. "
             "The synthetic benchmark is not nuScenes: compare signs and sizes of differences, not absolute "
             "numbers.", ""]
    summ = payload["summary"]
    if "iv" in summ:
        lines += ["## Table IV: architectural components", "",
                  "| Method | SC IoU (ours) | Δ SC IoU | SSC mIoU (ours) | Δ SSC mIoU | SC IoU (paper) | SSC mIoU (paper) |",
                  "|---|---|---|---|---|---|---|"]
        for row, e in summ["iv"].items():
            p = PAPER["iv"][row]
            ref = row == e["reference"]
            lines.append(f"| {p['label']} (`{row}`) | {_pm(e['iou'])} | {_diff(e['iou'], ref)} | {_pm(e['miou'])} | "
                         f"{_diff(e['miou'], ref)} | {p['iou']:.2f} | {p['miou']:.2f} |")
        lines.append("")
    if "v" in summ:
        lines += ["## Table V: ray sampling", "",
                  "| Method | Point | SC IoU (ours) | Δ SC IoU | SSC mIoU (ours) | Δ SSC mIoU | SC IoU (paper) | "
                  "SSC mIoU (paper) |", "|---|---|---|---|---|---|---|---|"]
        for row, e in summ["v"].items():
            p = PAPER["v"][row]
            ref = row == e["reference"]
            lines.append(f"| {p['label']} (`{row}`) | {p['points']} | {_pm(e['iou'])} | {_diff(e['iou'], ref)} | "
                         f"{_pm(e['miou'])} | {_diff(e['miou'], ref)} | {p['iou']:.2f} | {p['miou']:.2f} |")
        lines += ["", "`occupancy-aware-32` is the `full` configuration (same runs).", ""]
    if "vi" in summ:
        bench = _bench(settings)
        lines += ["## Table VI: efficiency of the NeRF branch", "",
                  "| Method | mIoU (ours) | Δ mIoU | Memory GiB (ours) | Latency s (ours) | mIoU (paper) | "
                  "Memory G (paper) | Latency ms (paper) |", "|---|---|---|---|---|---|---|---|"]
        p = PAPER["vi"]["fb-occ"]
        lines.append(f"| {p['label']} | — | — | — | — | {p['miou']:.2f} | {p['memory_g']:.2f} | {p['latency_ms']} |")
        for row, e in summ["vi"].items():
            p = PAPER["vi"][row]
            ref = row == e["reference"]
            b = (bench or {}).get(BENCH_NAMES.get(row, ""), {}) or {}
            mem = f"{b['peak_rss_gib']:.2f}" if isinstance(b.get("peak_rss_gib"), (int, float)) else "—"
            lat = f"{b['forward_s']:.1f}" if isinstance(b.get("forward_s"), (int, float)) else "—"
            lines.append(f"| {p['label']} (`{row}`) | {_pm(e['miou'])} | {_diff(e['miou'], ref)} | {mem} | {lat} | "
                         f"{p['miou']:.2f} | {p['memory_g']:.2f} | {p['latency_ms']} |")
        if bench is None:
            lines += ["", f"Efficiency columns empty: no `{settings.bench_json}` (write it with "
                          f"`python benchmarks/bench_model.py --json {settings.bench_json}`, then rerun this "
                          "command: finished runs are skipped)."]
        else:
            lines += ["", f"Efficiency: `{settings.bench_json}` (benchmarks/bench_model.py: nuScenes-scale inference "
                          "forward on this CPU, peak RSS; the paper: A800 GPU)."]
        lines.append("")
    if "quick" in summ:
        lines += ["## Quick: full vs w.o. NeRF vs SurroundOcc", "",
                  "| Row | SC IoU (ours) | Δ SC IoU | SSC mIoU (ours) | Δ SSC mIoU | SC IoU (paper) | SSC mIoU (paper) |",
                  "|---|---|---|---|---|---|---|"]
        for row, e in summ["quick"].items():
            ref = row == e["reference"]
            pi = PAPER["iv"].get(row, {}).get("iou")
            pm = PAPER["iv"].get(row, PAPER["vi"].get(row, {})).get("miou")
            lines.append(f"| `{row}` | {_pm(e['iou'])} | {_diff(e['iou'], ref)} | {_pm(e['miou'])} | "
                         f"{_diff(e['miou'], ref)} | {'—' if pi is None else f'{pi:.2f}'} | "
                         f"{'—' if pm is None else f'{pm:.2f}'} |")
        lines.append("")
    vis_rows = [(t, r, e) for t, rows in summ.items() for r, e in rows.items() if "visible" in e]
    if vis_rows:
        lines += ["## Visible vs occluded voxels (camera mask of the val scenes)", "",
                  "| Table | Row | SC IoU visible | SC IoU occluded | mIoU visible | mIoU occluded |", "|---|---|---|---|---|---|"]
        for t, r, e in vis_rows:
            lines.append(f"| {t} | `{r}` | {_pm(e['visible']['iou'])} | {_pm(e['occluded']['iou'])} | "
                         f"{_pm(e['visible']['miou'])} | {_pm(e['occluded']['miou'])} |")
        lines.append("")
    loss_rows = {r: e["loss_at"] for rows in summ.values() for r, e in rows.items() if "loss_at" in e}
    if loss_rows:
        lines += ["## Learning curves (training loss, mean over seeds, at a fraction of the budget)", "",
                  "| Row | 25 % | 50 % | 75 % | 100 % |", "|---|---|---|---|---|"]
        for r, la in loss_rows.items():
            lines.append(f"| `{r}` | " + " | ".join(f"{la[k]:.3f}" for k in ("25%", "50%", "75%", "100%")) + " |")
        lines += ["", "Per-run curves: `loss_curve` in results.json; full logs in runs/<row>/seed<k>/log.jsonl.", ""]
    band_rows = [(t, r, e) for t, rows in summ.items() for r, e in rows.items() if "range" in e]
    if band_rows:
        names = list(band_rows[0][2]["range"])
        lines += ["## By range band (horizontal distance of the voxel centre to the ego, m)", "",
                  "| Table | Row | " + " | ".join(f"SC IoU {n}" for n in names) + " | "
                  + " | ".join(f"mIoU {n}" for n in names) + " |", "|---|---|" + "---|" * (2 * len(names))]
        for t, r, e in band_rows:
            cells = [_pm(e["range"][n]["iou"]) for n in names] + [_pm(e["range"][n]["miou"]) for n in names]
            lines.append(f"| {t} | `{r}` | " + " | ".join(cells) + " |")
        lines.append("")
    lines += [f"Commit(s): {', '.join(sorted({r['commit'] for r in payload['runs']}))}.", ""]
    return "\n".join(lines)


def plot_table(table: str, entries: dict) -> bytes:
    """PNG bytes: SC IoU and SSC mIoU bars (mean over seeds, %) with 95 % CI whiskers of the mean, and the
    paper's value of each row as a marker (SurroundOcc-nuScenes, another scale: read the pattern)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(entries)
    paper = PAPER.get(table, {})
    fig, axes = plt.subplots(1, 2, figsize=(max(7.0, 2.0 + 1.4 * len(rows)), 3.8))
    for ax, key, title in zip(axes, ("iou", "miou"), ("SC IoU (%)", "SSC mIoU (%)")):
        means, errs = [], []
        for r in rows:
            e = entries[r][key]
            n = len(e["values"])
            half = t975(n - 1) * e["std"] / math.sqrt(n) if n > 1 and math.isfinite(e["std"]) else 0.0
            means.append(100 * e["mean"] if math.isfinite(e["mean"]) else 0.0)
            errs.append(100 * half)
        ax.bar(range(len(rows)), means, yerr=errs, capsize=4, color="#5b8def", label="ours (synthetic)")
        marks = [(i, paper[r][key]) for i, r in enumerate(rows) if key in paper.get(r, {})]
        if marks:
            ax.plot([i for i, _ in marks], [v for _, v in marks], "D", color="#d62728", label="paper (nuScenes)")
        ax.set_xticks(range(len(rows)), rows, rotation=30, ha="right", fontsize=8)
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle(f"Table {table.upper()}: mean over seeds, whiskers = 95 % CI of the mean", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def write_outputs(settings: Settings, payload: dict) -> None:
    write_json(settings.out / "results.json", payload)
    write_text(settings.out / "tables.md", tables_markdown(settings, payload))
    for table, entries in payload["summary"].items():
        write_bytes(settings.out / f"table_{table}.png", plot_table(table, entries))


def main(table: str, out: str | os.PathLike = "runs/tables", steps: int | None = None, seeds: int | None = None,
         num_train: int = DEFAULT_NUM_TRAIN, num_val: int = DEFAULT_NUM_VAL, extra: Sequence[str] = (),
         bench_json: str | os.PathLike | None = None, only: Sequence[str] = (),
         log: Callable[[str], None] | None = None) -> dict:
    """Entry point of ``hybridocc ablate``."""
    quick = table == "quick"
    out = Path(out)
    settings = Settings(
        table=table, steps=int(steps if steps is not None else (QUICK_STEPS if quick else DEFAULT_STEPS)),
        seeds=int(seeds if seeds is not None else (QUICK_SEEDS if quick else DEFAULT_SEEDS)),
        num_train=int(num_train), num_val=int(num_val), out=out, data=(out / "data").resolve(),
        extra=tuple(extra), bench_json=Path(bench_json) if bench_json else out / "bench_model.json", only=tuple(only))
    return run_table(settings, log or (lambda m: print(m, flush=True)))


__all__ = ["ROWS", "TABLES", "PAPER", "Settings", "main", "mean_std", "paired_ci", "run_table", "t975"]
