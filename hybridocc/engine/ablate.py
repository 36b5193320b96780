"""``hybridocc ablate --table NAME``: the paper's ablation tables (IV, V, VI) and the ``decide`` table re-run
on the embedded benchmark.

Every row is a list of ``--set`` overrides on the ``synthetic`` preset, in the demo's recipe: what preset ``demo``
sets over ``synthetic`` at the model, loss and optimisation keys (:func:`recipe`; not its budget and cadence),
then the row's own overrides, then the invocation's extra ones. Every (row, seed) is trained under the same budget (``steps`` optimizer steps of the
preset's ``train.batch_size`` on the same training scenes) into ``<out>/runs/<run>/seed<k>/`` with the ordinary
trainer: two gloo data-parallel ranks where the demo would start two (:func:`hybridocc.demo.auto_procs`), else
in this process; ``--resume`` machinery, so a killed run continues from its newest checkpoint. The trainer's
final validation (``evaluate_model`` on the final weights over the val scenes, never the training scenes: the
evaluation of ``hybridocc eval``) is written to ``result.json`` there.

A finished run is reused only when its overrides and its code version (:func:`code_version`: a hash of the
package's ``*.py`` / ``*.yaml`` files) are this invocation's; any other run folder is moved aside to
``<run>.stale-<its code version>`` and trained again from scratch (a checkpoint of other code is never resumed).

Seeds are paired: seed k sets ``train.seed = k`` in every row, i.e. the same data order (the sampler's
shuffle) and the same RNG streams, so row - reference differences are taken per seed (over the seeds both
rows have) and their 95 % confidence interval is mean ± t(0.975, n-1) · sd / sqrt(n) over the n paired seeds.

Rows whose overrides are identical share one run: ``occupancy-aware-32`` (Table V) is the ``full``
configuration (occupancy-aware sampling, 32 points per ray), so it reads ``runs/full``.

Outputs in ``<out>``: ``results.json`` ({"runs": [...], "summary": {...}, "settings": {...}}),
``tables.md`` (ours beside the paper's numbers) and ``table_<iv|v|vi|decide|quick>.png`` (bars with CI whiskers).
"""

from __future__ import annotations

import hashlib
import math
import os
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from hybridocc.fileio import write_bytes, write_json, write_text
from hybridocc.demo import DEFAULTS as _DEMO_DEFAULTS

PRESET = "synthetic"
FULL = ("model.nerf.field=resnet", "model.nerf.points_per_ray=32", "model.nerf.num_candidates=128")
"""The paper's full model on the synthetic preset: SceneRF ResnetFC field (the preset's 64 wide, 2 blocks),
occupancy-aware sampling of 32 of 128 candidates per ray (the synthetic preset itself uses the tiny field
and 16 of 64)."""
SURROUNDOCC = (
    "model.arch=surroundocc", "model.nerf.enabled=false", "loss.scal=true",
    "model.surroundocc.embed_dims=[64,64,48]", "model.surroundocc.num_layers=[2,1,1]",
    "model.surroundocc.num_points=[4,4,2]", "model.surroundocc.decoder_dims=[64,48,32,32]",
    "model.transformer.column_anchors=[]", "model.transformer.depth_cue=false",
)
"""The SurroundOcc baseline at the synthetic preset's widths (its queries as wide as HybridOcc's levels), with
SurroundOcc's one reference point per voxel and no depth cue (the demo's recipe adds both to HybridOcc)."""

ORACLE_PRECISION = (0.89, 0.93, 0.89)
"""The real branch's measured NeRF-proposal precision per level (V2, V3, V4): O_imp of the demo recipe's
field against the level's GT on the val split (``hybridocc eval``'s ``nerf_proposals``, docs/performance.md);
the degraded oracle's target (``model.nerf.oracle_precision``)."""
ORACLE_RECALL = (0.88, 0.67, 0.61)
"""The real branch's measured NeRF-proposal recall per level (V2, V3, V4), measured like
:data:`ORACLE_PRECISION` (``model.nerf.oracle_recall``)."""


def _values(v: Sequence[float]) -> str:
    return "[" + ",".join(f"{x:g}" for x in v) + "]"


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
    "oracle-proposals": FULL + ("model.nerf.oracle=gt",),
    "oracle-degraded": FULL + ("model.nerf.oracle=degraded", f"model.nerf.oracle_precision={_values(ORACLE_PRECISION)}",
                               f"model.nerf.oracle_recall={_values(ORACLE_RECALL)}"),
    "nerf-no-encoder-grad": FULL + ("model.nerf.encoder_grad=false",),
    "no-train-proposals": FULL + ("model.nerf.train_proposals=false",),
    "no-encoder-grad-no-train-proposals": FULL + ("model.nerf.encoder_grad=false", "model.nerf.train_proposals=false"),
}
"""Row name -> overrides on the synthetic preset + the demo recipe (later overrides win)."""

TABLES: dict[str, tuple[str, ...]] = {
    "iv": ("no-transformer", "no-nerf", "no-sparse-conv", "full"),
    "v": ("hierarchical-64", "probabilistic-32", "occupancy-aware-16", "occupancy-aware-32", "occupancy-aware-64"),
    "vi": ("surroundocc", "full", "tiny-field"),
    "decide": ("full", "no-nerf", "oracle-proposals", "oracle-degraded", "nerf-no-encoder-grad", "no-train-proposals",
               "no-encoder-grad-no-train-proposals"),
}
"""Table -> its rows, in the paper's order (``decide``: what the NeRF branch adds, and through what)."""
ALL = ("iv", "v", "vi", "decide")
"""The tables of ``--table all``."""
QUICK = ("full", "no-nerf", "surroundocc")
TABLE_CHOICES = (*TABLES, "quick", "all")
REFERENCE_ROW = {"iv": "full", "v": "occupancy-aware-32", "vi": "full", "decide": "full"}
"""The row each table's differences are taken against (the paper's "Ours")."""
DECIDE_GRID = {(True, True): "full", (False, True): "nerf-no-encoder-grad", (True, False): "no-train-proposals",
               (False, False): "no-encoder-grad-no-train-proposals"}
"""The decide table's 2x2: (encoder gradient from L_imp, implicit proposals in the training queries) -> row."""
TITLES = {"iv": "Table IV", "v": "Table V", "vi": "Table VI", "decide": "Decide", "quick": "Quick"}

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

DECIDE_LABELS = {
    "full": "Ours (NeRF proposals, L_imp into the encoder)", "no-nerf": "w.o. NeRF branch",
    "oracle-proposals": "GT occupancy as the implicit proposals",
    "oracle-degraded": "GT degraded to the branch's precision / recall",
    "nerf-no-encoder-grad": "L_imp without gradient into the encoder",
    "no-train-proposals": "no implicit proposals in training",
    "no-encoder-grad-no-train-proposals": "neither",
}
"""Labels of the decide table's rows."""

BENCH_NAMES = {"full": "hybridocc-resnet", "tiny-field": "hybridocc-tiny", "surroundocc": "surroundocc"}
"""Table VI row -> config name in ``benchmarks/bench_model.py --json`` output."""

# budget of `make tables`: the demo's regime (steps and scenes, hybridocc.demo.DEFAULTS; docs/performance.md
# has the validation curve it was chosen from)
DEFAULT_STEPS = _DEMO_DEFAULTS["steps"]
DEFAULT_SEEDS = 3
QUICK_STEPS = _DEMO_DEFAULTS["steps"]
QUICK_SEEDS = 3
ROW_SEEDS = {"full": 5, "no-nerf": 5}
"""Seeds of these rows in the full tables (not ``quick``, not with ``--seeds``): the rows most differences are
taken against or about."""
DEFAULT_NUM_TRAIN = _DEMO_DEFAULTS["num_train"]
DEFAULT_NUM_VAL = _DEMO_DEFAULTS["num_val"]
"""The demo's scene counts."""
DATA_SEED = 14
"""Seed of the benchmark scenes (fixed: every row and seed trains and evaluates on the same scenes)."""
EVAL_KEYS = ("iou", "miou", "per_class_iou", "precision", "recall", "visible", "occluded", "range", "non_ground",
             "above_ground", "by_height", "depth", "depth_cue", "nerf_proposals", "proposals")
"""The evaluation results a run's result.json carries (those of ``hybridocc eval``; null where not defined)."""
RUN_MARKER = "ablate_run.json"
"""In a run folder from the start of its training: the overrides and code version it trains with."""


def recipe() -> tuple[str, ...]:
    """The demo's recipe as ``--set`` overrides on :data:`PRESET`: what preset ``demo`` sets over ``synthetic``
    at the model, loss and optimisation keys, not its budget and cadence (the tables set their own;
    :func:`hybridocc.demo.recipe_overrides`)."""
    from hybridocc.demo import recipe_overrides

    return recipe_overrides()


def code_version(package: Path | None = None) -> str:
    """sha256 (first 12 hex digits) over the sorted relative paths and the bytes of every ``*.py`` and ``*.yaml``
    file under the ``hybridocc`` package: any code or preset change gives another version, a change of the
    docs or the tests does not."""
    package = Path(package) if package is not None else Path(__file__).resolve().parents[1]
    files = sorted((p for pattern in ("*.py", "*.yaml") for p in package.rglob(pattern) if p.is_file()),
                   key=lambda p: p.relative_to(package).as_posix())
    digest = hashlib.sha256()
    for p in files:
        data = p.read_bytes()
        digest.update(f"{package.name}/{p.relative_to(package).as_posix()}\0{len(data)}\0".encode())
        digest.update(data)
    return digest.hexdigest()[:12]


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
    """One invocation's budget: steps per run, seeds 0..n-1 per row, scene counts, folders, code version."""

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
    row_seeds: tuple[tuple[str, int], ...] = ()
    """(row, seeds) pairs that override ``seeds`` for those rows (:data:`ROW_SEEDS` in the full tables)."""
    code_version: str = ""
    """The code the runs are trained with (:func:`code_version`); part of each run's identity."""

    def rows(self) -> list[tuple[str, str]]:
        """(table, row) pairs in output order."""
        names = {"all": ALL, "quick": ("quick",)}.get(self.table, (self.table,))
        out = []
        for t in names:
            out += [(t, r) for r in (QUICK if t == "quick" else TABLES[t]) if not self.only or r in self.only]
        if not out:
            raise ValueError(f"--rows {','.join(self.only)}: none of them is a row of table {self.table}")
        return out

    def seeds_of(self, row: str) -> int:
        """Paired seeds of ``row``: 0..n-1."""
        return dict(self.row_seeds).get(row, self.seeds)


def run_name(row: str) -> str:
    """The run folder a row trains in: the first row in ROWS with the same overrides (full for
    occupancy-aware-32)."""
    for name, ov in ROWS.items():
        if ov == ROWS[row]:
            return name
    return row


def row_overrides(settings: Settings, row: str, seed: int) -> list[str]:
    """The run's ``--set`` overrides on the preset: the budget, the demo's :func:`recipe`, the row's own, the
    invocation's extra ones (later ones win)."""
    # val_every = steps: no validation before the end (the trainer's final validation is the row's result)
    return [f"train.max_steps={settings.steps}", f"train.seed={seed}", f"train.val_every={settings.steps}",
            f"train.ckpt_every={max(settings.steps // 4, 1)}", "train.log_every=5",
            *recipe(), *ROWS[row], *settings.extra]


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


def run_state(settings: Settings, run: str, seed: int) -> tuple[str, str]:
    """What a (run, seed) folder holds for this invocation -> (state, why): "finished" (a result of these
    overrides and this code version: reused), "resume" (a started training of them: continued from its
    newest checkpoint), "stale" (anything else: why says what differs; trained again from scratch) or "new"."""
    run_dir = _run_dir(settings, run, seed)
    overrides, version = row_overrides(settings, run, seed), settings.code_version
    for name, state in (("result.json", "finished"), (RUN_MARKER, "resume")):
        record = _read_json(run_dir / name)
        if record is None:
            continue
        if record.get("overrides") != overrides:
            return "stale", f"its {name} holds other overrides"
        if record.get("code_version") != version:
            return "stale", (f"its {name} is of code version {record.get('code_version') or 'unknown'}, this code "
                             f"is {version}")
        return state, ""
    if run_dir.is_dir() and any(run_dir.iterdir()):
        return "stale", "it holds files of a run without a record of its overrides and code version"
    return "new", ""


def _move_aside(run_dir: Path) -> Path:
    """Rename a stale run folder to ``<run>.stale-<its code version>`` (``-2``, ``-3``, ... when taken)."""
    record = _read_json(run_dir / "result.json") or _read_json(run_dir / RUN_MARKER) or {}
    stem = f"{run_dir.name}.stale-{record.get('code_version') or 'unknown'}"
    dest, k = run_dir.with_name(stem), 1
    while dest.exists():
        k += 1
        dest = run_dir.with_name(f"{stem}-{k}")
    os.replace(run_dir, dest)
    return dest


def _train(settings: Settings, cfg, overrides: list[str], run_dir: Path, resume: bool) -> dict:
    """Train one run: with the demo's data-parallel ranks where it would start them, else in this process ->
    the TrainResult as a dict."""
    from hybridocc.demo import DemoError, auto_procs, rank_overrides, train_ddp
    from hybridocc.engine.trainer import TrainOptions, train

    procs = auto_procs(cfg)
    if procs > 1:
        try:
            return train_ddp([*overrides, *rank_overrides(cfg, procs)], settings.data, run_dir, procs, resume,
                             progress=False, preset=PRESET)
        except DemoError as exc:
            raise RuntimeError(f"{run_dir}: {exc}") from None
    return vars(train(cfg, run_dir, str(settings.data), TrainOptions(resume=resume, progress=False)))


def run_one(settings: Settings, row: str, seed: int, log: Callable[[str], None] = print) -> dict:
    """Train (or continue) and evaluate one (row, seed); returns its result.json payload."""
    from hybridocc.config import load_config
    from hybridocc.engine.checkpoint import latest_checkpoint

    run_dir = _run_dir(settings, row, seed)
    overrides = row_overrides(settings, row, seed)
    state, why = run_state(settings, row, seed)
    if state == "finished":
        return _read_json(run_dir / "result.json")
    if state == "stale":
        dest = _move_aside(run_dir)
        log(f"ablate: {run_name(row)} seed {seed}: trained again from scratch ({why}); the old folder is {dest}")
    cfg = load_config(PRESET, overrides=overrides)
    write_json(run_dir / RUN_MARKER, {"overrides": overrides, "code_version": settings.code_version})
    timing = _read_json(run_dir / "ablate_time.json") or {}
    t0 = time.time()
    res = _train(settings, cfg, overrides, run_dir, resume=latest_checkpoint(run_dir) is not None)
    train_s = float(timing.get("train_s", 0.0)) + (time.time() - t0)
    write_json(run_dir / "ablate_time.json", {"train_s": train_s})
    if res.get("status") != "finished":  # SIGINT / SIGTERM: the trainer saved a checkpoint; exit code 3
        import signal

        from hybridocc.engine.signals import Interrupted

        raise Interrupted(signal.SIGINT, f"{run_dir}: training interrupted at step {res.get('step', '?')} "
                                         "(checkpoint saved); rerun the same command to continue")
    # the trainer's final validation: evaluate_model (hybridocc eval's evaluation) of the final weights, whole val split
    metrics = res.get("val_metrics") or {}
    if metrics.get("iou") is None:
        from hybridocc.engine.inference import evaluate_checkpoint

        metrics = evaluate_checkpoint(res["last_checkpoint"], str(settings.data), "val", progress=False)
    payload = {
        "run": run_name(row), "seed": seed, "overrides": overrides, "code_version": settings.code_version,
        "steps": int(res["step"]), "batch_size": int(cfg.train.batch_size), "wall_s": train_s,
        "loss_curve": loss_curve(run_dir / "log.jsonl"),
        "samples_per_second": float(res.get("samples_per_second") or math.nan),
        "checkpoint": str(res["last_checkpoint"]), "commit": git_commit(),
        "num_val_samples": int(metrics.get("num_samples", 0)), **{k: metrics.get(k) for k in EVAL_KEYS},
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
    if settings.table not in TABLE_CHOICES:
        raise ValueError(f"--table: expected one of {', '.join(TABLE_CHOICES)}; got {settings.table!r}")
    unknown = [r for r in settings.only if r not in ROWS]
    if unknown:
        raise ValueError(f"--rows: unknown row(s) {unknown}; rows are {', '.join(ROWS)}")
    if settings.steps < 1 or settings.seeds < 1 or any(n < 1 for _, n in settings.row_seeds):
        raise ValueError(f"ablate: --steps and --seeds must be >= 1, got {settings.steps}, {settings.seeds}")
    if not settings.code_version:
        raise ValueError("ablate: Settings.code_version is empty (hybridocc.engine.ablate.code_version() gives it)")
    pairs = settings.rows()  # refuses an empty row selection before any work
    settings.out.mkdir(parents=True, exist_ok=True)
    ensure_data(settings, log)
    jobs: list[tuple[str, int]] = []  # unique (run, seed), seed-major so every seed's rows finish together
    for seed in range(max(settings.seeds_of(row) for _, row in pairs)):
        for _, row in pairs:
            key = (run_name(row), seed)
            if seed < settings.seeds_of(row) and key not in jobs:
                jobs.append(key)
    states = {k: run_state(settings, *k) for k in jobs}
    done = {k for k in jobs if states[k][0] == "finished"}
    todo = [k for k in jobs if k not in done]
    stale = [k for k in todo if states[k][0] == "stale"]
    seeds = sorted({settings.seeds_of(r) for _, r in pairs})
    log(f"ablate: table {settings.table}: {len(jobs)} runs ({len(done)} finished, {len(todo)} to go"
        f"{f', {len(stale)} of them again from scratch' if stale else ''}), {settings.steps} steps each, "
        f"{'/'.join(map(str, seeds))} seeds per row, code version {settings.code_version} -> {settings.out}")
    for run, seed in stale:
        log(f"ablate: {run} seed {seed} is redone: {states[(run, seed)][1]}")
    results: dict[tuple[str, int], dict] = {}
    spent, t_start = 0.0, time.time()
    for run, seed in jobs:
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


def _num(v) -> float:
    return math.nan if v is None else float(v)


# ------------------------------------------------------------------------------------------ outputs
FINEST = 4
"""The model level the depth and NeRF-proposal columns read (V4)."""


def _at_level(rows, level: int, key: str):
    """The ``key`` of the row with ``"level": level`` in an eval result's per-level list (None if absent)."""
    for r in rows or ():
        if isinstance(r, dict) and r.get("level") == level:
            return r.get(key)
    return None


SCALARS: dict[str, Callable[[dict], Any]] = {
    "non_ground": lambda r: (r.get("non_ground") or {}).get("iou"),
    "above_ground": lambda r: (r.get("above_ground") or {}).get("iou"),
    "depth_abs_rel_v4": lambda r: _at_level(r.get("depth"), FINEST, "abs_rel"),
    "nerf_precision_v4": lambda r: _at_level(r.get("nerf_proposals"), FINEST, "precision"),
    "nerf_beyond_explicit_v4": lambda r: _at_level(r.get("nerf_proposals"), FINEST, "recall_beyond_explicit"),
}
"""Summary values per run beside SC IoU / mIoU: non-ground and above-ground SC IoU, V4's rendered-depth AbsRel,
V4's NeRF-proposal precision and its recall on the GT voxels O_exp misses (None where the run has none, e.g. no
NeRF branch)."""
RUN_KEYS = ("non_ground", "above_ground", "by_height", "depth", "depth_cue", "nerf_proposals", "proposals")
"""Eval results copied from a run's result.json into its results.json entry."""


def _stats(values: Sequence[Any]) -> dict[str, Any]:
    """{"mean", "std", "n"} over the values that are defined (NaN / n 0 when none is)."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    m, sd = mean_std(v)
    return {"mean": m, "std": sd, "n": len(v)}


def _by_height(results: Sequence[dict]) -> list[dict[str, Any]] | None:
    """Mean over the runs of every z-layer's predicted and GT occupied voxels -> [{"z", "pred", "gt"}]."""
    layers = [r.get("by_height") for r in results if r.get("by_height")]
    if not layers:
        return None
    out = []
    for z in range(min(len(x) for x in layers)):
        out.append({"z": layers[0][z].get("z", z),
                    "pred": mean_std([_num(x[z].get("pred")) for x in layers])[0],
                    "gt": mean_std([_num(x[z].get("gt")) for x in layers])[0]})
    return out


def collect(settings: Settings, pairs: list[tuple[str, str]], results: dict) -> dict:
    runs, summary = [], {}
    for table, row in pairs:
        for seed in range(settings.seeds_of(row)):
            r = results[(run_name(row), seed)]
            runs.append({"table": table, "row": row, "seed": seed, "iou": r["iou"], "miou": r["miou"],
                         "per_class_iou": r["per_class_iou"], "steps": r["steps"], "wall_s": r["wall_s"],
                         "commit": r["commit"], "code_version": r.get("code_version"),
                         "run_dir": str(_run_dir(settings, row, seed)),
                         "batch_size": r["batch_size"], "visible": r.get("visible"),
                         "occluded": r.get("occluded"), "range": r.get("range"), "overrides": list(ROWS[row]),
                         **{k: r.get(k) for k in RUN_KEYS}, "loss_curve": r.get("loss_curve", [])})
    for table in dict.fromkeys(t for t, _ in pairs):
        rows = [r for t, r in pairs if t == table]
        ref = REFERENCE_ROW.get(table, "full")
        ref = ref if ref in rows else rows[0]
        summary[table] = {}
        for row in rows:
            n = settings.seeds_of(row)
            mine = [results[(run_name(row), s)] for s in range(n)]
            theirs = [results[(run_name(ref), s)] for s in range(settings.seeds_of(ref))]
            paired = min(len(mine), len(theirs))  # the seeds both rows have
            entry: dict[str, Any] = {"reference": ref, "n": n}
            for key in ("iou", "miou"):
                vals = [_num(r[key]) for r in mine]
                refv = [_num(r[key]) for r in theirs]
                m, sd = mean_std(vals)
                entry[key] = {"mean": m, "std": sd, "values": vals,
                              "diff": paired_ci(vals[:paired], refv[:paired])}
            for key, read in SCALARS.items():
                entry[key] = _stats([read(r) for r in mine])
            heights = _by_height(mine)
            if heights is not None:
                entry["by_height"] = heights
            for key in ("visible", "occluded"):
                vals = [r.get(key) for r in mine]
                if all(v is not None for v in vals):
                    entry[key] = {k: dict(zip(("mean", "std"), mean_std([_num(v[k]) for v in vals])))
                                  for k in ("iou", "miou")}
            bands = [r.get("range") for r in mine]
            if all(b is not None for b in bands):
                entry["range"] = {name: {k: dict(zip(("mean", "std"), mean_std([_num(b[name][k]) for b in bands])))
                                         for k in ("iou", "miou")} for name in bands[0]}
            curves = [r.get("loss_curve") or [] for r in mine]
            if all(curves):
                entry["loss_at"] = {f"{q}%": mean_std([_loss_at(c, q / 100) for c in curves])[0] for q in (25, 50, 75, 100)}
            summary[table][row] = entry
    rows = dict.fromkeys(r for _, r in pairs)
    return {"runs": runs, "summary": summary, "settings": {
        "table": settings.table, "preset": PRESET, "recipe": list(recipe()), "steps": settings.steps,
        "seeds": {r: list(range(settings.seeds_of(r))) for r in rows}, "num_train": settings.num_train,
        "num_val": settings.num_val, "data": str(settings.data), "data_seed": DATA_SEED,
        "code_version": settings.code_version, "extra_overrides": list(settings.extra),
        "rows": {r: list(ROWS[r]) for r in rows},
        "units": "iou / miou / per_class_iou / non_ground / above_ground / precision are fractions (SSCMetric); "
                 "depth abs_rel is relative; tables.md shows percent"}}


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


def _pm(e: dict | None, scale: float = 100.0, digits: int = 2) -> str:
    """mean ± std (in %, or times ``scale``), "—" when undefined."""
    if not e or not math.isfinite(e["mean"]):
        return "—"
    m, s = scale * e["mean"], scale * e["std"]
    return f"{m:.{digits}f} ± {s:.{digits}f}" if math.isfinite(s) else f"{m:.{digits}f}"


def _diff(e: dict, is_ref: bool) -> str:
    if is_ref:
        return "(reference)"
    d = e["diff"]
    lo, hi = d["ci95"]
    if not math.isfinite(d["mean"]):
        return "—"
    ci = f" [{100 * lo:+.2f}, {100 * hi:+.2f}]" if math.isfinite(lo) else " [n < 2]"
    return f"{100 * d['mean']:+.2f}{ci}"


METRIC_HEAD = ("SC IoU (ours)", "Δ SC IoU", "SSC mIoU (ours)", "Δ SSC mIoU", "non-ground SC IoU",
               "above-ground SC IoU", "depth AbsRel V4", "NeRF-proposal precision V4",
               "NeRF recall where O_exp misses V4")
"""The columns every table has (ours, in %; AbsRel as a ratio)."""


def _metric_cells(e: dict, is_ref: bool) -> list[str]:
    return [_pm(e["iou"]), _diff(e["iou"], is_ref), _pm(e["miou"]), _diff(e["miou"], is_ref),
            _pm(e.get("non_ground")), _pm(e.get("above_ground")), _pm(e.get("depth_abs_rel_v4"), 1.0, 3),
            _pm(e.get("nerf_precision_v4")), _pm(e.get("nerf_beyond_explicit_v4"))]


def _head(*cols: str) -> list[str]:
    return ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]


def _paper(v) -> str:
    return "—" if v is None else f"{v:.2f}"


def _decide_lines(summ: dict) -> list[str]:
    """The decide table: its rows, the 2x2 of encoder gradient x training proposals, and the oracle bound."""
    lines = ["## Decide: what the NeRF branch adds, and through what", "", *_head("Method", *METRIC_HEAD)]
    for row, e in summ.items():
        lines.append(f"| {DECIDE_LABELS.get(row, row)} (`{row}`) | " + " | ".join(_metric_cells(e, row == e["reference"]))
                     + " |")
    for key, name in (("iou", "SC IoU"), ("miou", "SSC mIoU")):
        lines += ["", f"{name}, 2×2 (rows: L_imp's gradient into the image encoder; columns: implicit proposals in the "
                      "training queries; Δ to `full` with its 95 % CI):", "",
                  *_head("encoder gradient \\ training proposals", "on", "off")]
        for grad in (True, False):
            cells = []
            for props in (True, False):
                row = DECIDE_GRID[(grad, props)]
                e = summ.get(row)
                if e is None:  # not among the rows run (--rows)
                    cells.append("—")
                    continue
                diff = "reference" if row == e["reference"] else _diff(e[key], False)
                cells.append(f"{_pm(e[key])} ({diff}, `{row}`)")
            lines.append(f"| {'on' if grad else 'off'} | " + " | ".join(cells) + " |")
    for row, what in (("oracle-proposals", "Oracle bound"), ("oracle-degraded", "Degraded oracle")):
        e = summ.get(row)
        if e is None or e["reference"] == row:
            continue
        n = e["iou"]["diff"]["n"]
        lines += ["", f"{what} (`{row}` − `{e['reference']}`, {n} paired seed{'s' * (n != 1)}): SC IoU "
                      f"{_diff(e['iou'], False)}, SSC mIoU {_diff(e['miou'], False)}."]
    lines += ["", "`oracle-proposals`: the implicit proposals of the union are the GT occupancy of each NeRF level "
                  "(the branch still trains): what the hybrid union could add at most. `oracle-degraded`: that GT "
                  f"with the real branch's V2/V3/V4 precision {_values(ORACLE_PRECISION)} and recall "
                  f"{_values(ORACLE_RECALL)} (demo recipe).", ""]
    return lines


def tables_markdown(settings: Settings, payload: dict) -> str:
    s = payload["settings"]
    counts = sorted({len(v) for v in s["seeds"].values()})
    seeds = " or ".join(str(c) for c in counts)
    more = ", ".join(f"`{r}` {len(v)}" for r, v in s["seeds"].items() if len(v) != settings.seeds)
    lines = [f"# The paper's ablations on the synthetic benchmark (`hybridocc ablate --table {settings.table}`)", "",
             f"Each row: preset `{PRESET}` + the recipe of preset `demo` (`{' '.join(s['recipe'])}`) + the row's "
             f"overrides, {s['steps']} steps of batch {payload['runs'][0]['batch_size'] if payload['runs'] else '?'} on the same "
             f"{s['num_train']} training scenes, evaluated on {s['num_val']} val scenes; {seeds} paired seeds per row"
             f"{f' ({more})' if more else ''} "
             "(seed = data order + init). Ours: mean ± std over seeds, in %; Δ: paired difference to the reference "
             "row over the seeds both have, with its 95 % confidence interval (t distribution over the seeds). "
             "Non-ground / above-ground: SC IoU of the non-ground classes / of the z-layers above the lowest; depth "
             "AbsRel V4: the NeRF branch's rendered depth against LiDAR at V4 (— without the branch); NeRF-proposal "
             "precision V4: its implicit proposals alone at every voxel. Paper: SurroundOcc-nuScenes val, in %. The "
             "synthetic benchmark is not nuScenes: compare signs and sizes of differences, not absolute numbers.", ""]
    summ = payload["summary"]
    if "iv" in summ:
        lines += ["## Table IV: architectural components", "",
                  *_head("Method", *METRIC_HEAD, "SC IoU (paper)", "SSC mIoU (paper)")]
        for row, e in summ["iv"].items():
            p = PAPER["iv"][row]
            lines.append(f"| {p['label']} (`{row}`) | " + " | ".join(_metric_cells(e, row == e["reference"]))
                         + f" | {p['iou']:.2f} | {p['miou']:.2f} |")
        lines.append("")
    if "v" in summ:
        lines += ["## Table V: ray sampling", "",
                  *_head("Method", "Point", *METRIC_HEAD, "SC IoU (paper)", "SSC mIoU (paper)")]
        for row, e in summ["v"].items():
            p = PAPER["v"][row]
            lines.append(f"| {p['label']} (`{row}`) | {p['points']} | "
                         + " | ".join(_metric_cells(e, row == e["reference"])) + f" | {p['iou']:.2f} | {p['miou']:.2f} |")
        lines += ["", "`occupancy-aware-32` is the `full` configuration (same runs).", ""]
    if "vi" in summ:
        bench = _bench(settings)
        lines += ["## Table VI: efficiency of the NeRF branch", "",
                  *_head("Method", *METRIC_HEAD, "Memory GiB (ours)", "Latency s (ours)", "mIoU (paper)",
                         "Memory G (paper)", "Latency ms (paper)")]
        p = PAPER["vi"]["fb-occ"]
        lines.append(f"| {p['label']} | " + " | ".join("—" for _ in METRIC_HEAD)
                     + f" | — | — | {p['miou']:.2f} | {p['memory_g']:.2f} | {p['latency_ms']} |")
        for row, e in summ["vi"].items():
            p = PAPER["vi"][row]
            b = (bench or {}).get(BENCH_NAMES.get(row, ""), {}) or {}
            mem = f"{b['peak_rss_gib']:.2f}" if isinstance(b.get("peak_rss_gib"), (int, float)) else "—"
            lat = f"{b['forward_s']:.1f}" if isinstance(b.get("forward_s"), (int, float)) else "—"
            lines.append(f"| {p['label']} (`{row}`) | " + " | ".join(_metric_cells(e, row == e["reference"]))
                         + f" | {mem} | {lat} | {p['miou']:.2f} | {p['memory_g']:.2f} | {p['latency_ms']} |")
        if bench is None:
            lines += ["", f"Efficiency columns empty: no `{settings.bench_json}` (write it with "
                          f"`python benchmarks/bench_model.py --json {settings.bench_json}`, then rerun this "
                          "command: finished runs are skipped)."]
        else:
            lines += ["", f"Efficiency: `{settings.bench_json}` (benchmarks/bench_model.py: nuScenes-scale inference "
                          "forward on this CPU, peak RSS; the paper: A800 GPU)."]
        lines.append("")
    if "decide" in summ:
        lines += _decide_lines(summ["decide"])
    if "quick" in summ:
        lines += ["## Quick: full vs w.o. NeRF vs SurroundOcc", "",
                  *_head("Row", *METRIC_HEAD, "SC IoU (paper)", "SSC mIoU (paper)")]
        for row, e in summ["quick"].items():
            pi = PAPER["iv"].get(row, {}).get("iou")
            pm = PAPER["iv"].get(row, PAPER["vi"].get(row, {})).get("miou")
            lines.append(f"| `{row}` | " + " | ".join(_metric_cells(e, row == e["reference"]))
                         + f" | {_paper(pi)} | {_paper(pm)} |")
        lines.append("")
    height_rows: dict[str, list] = {}  # per run (rows sharing runs once: full for occupancy-aware-32), most seeds
    seen_n: dict[str, int] = {}
    for rows in summ.values():
        for r, e in rows.items():
            if e.get("by_height") and e["n"] > seen_n.get(run_name(r), 0):
                height_rows[run_name(r)], seen_n[run_name(r)] = e["by_height"], e["n"]
    if height_rows:
        layers = max(len(v) for v in height_rows.values())
        lines += ["## Predicted vs GT voxels per z-layer (val split, mean over seeds)", "",
                  *_head("Row", *(f"z{z}" for z in range(layers)))]
        for r, rows in height_rows.items():
            cells = [f"{h['pred']:.0f} / {h['gt']:.0f}" for h in rows] + ["—"] * (layers - len(rows))
            lines.append(f"| `{r}` | " + " | ".join(cells) + " |")
        lines += ["", "Per z-layer (z0 lowest): predicted / GT occupied voxels over the val split, summed over its "
                      "scenes. A row that puts (nearly) all its predictions in z0 has learned the ground only.", ""]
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
    versions = sorted({str(r.get("code_version")) for r in payload["runs"]})
    lines += [f"Commit(s): {', '.join(sorted({r['commit'] for r in payload['runs']}))}; code version(s): "
              f"{', '.join(versions)}.", ""]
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
    fig.suptitle(f"{TITLES.get(table, table)}: mean over seeds, whiskers = 95 % CI of the mean", fontsize=9)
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
    """Entry point of ``hybridocc ablate`` (arguments: :func:`make_settings`)."""
    settings = make_settings(table, out, steps, seeds, num_train, num_val, extra, bench_json, only)
    return run_table(settings, log or (lambda m: print(m, flush=True)))


def make_settings(table: str, out: str | os.PathLike = "runs/tables", steps: int | None = None,
                  seeds: int | None = None, num_train: int = DEFAULT_NUM_TRAIN, num_val: int = DEFAULT_NUM_VAL,
                  extra: Sequence[str] = (), bench_json: str | os.PathLike | None = None,
                  only: Sequence[str] = ()) -> Settings:
    """An invocation's settings: ``steps`` default ``DEFAULT_STEPS`` (``quick``: ``QUICK_STEPS``); ``seeds``
    (``--seeds``) every row's, by default ``DEFAULT_SEEDS`` with :data:`ROW_SEEDS` for its rows (``quick``:
    ``QUICK_SEEDS`` for all of its rows); this code's :func:`code_version`."""
    quick = table == "quick"
    out = Path(out)
    row_seeds = () if quick or seeds is not None else tuple(ROW_SEEDS.items())
    return Settings(
        table=table, steps=int(steps if steps is not None else (QUICK_STEPS if quick else DEFAULT_STEPS)),
        seeds=int(seeds if seeds is not None else (QUICK_SEEDS if quick else DEFAULT_SEEDS)),
        num_train=int(num_train), num_val=int(num_val), out=out, data=(out / "data").resolve(),
        extra=tuple(extra), bench_json=Path(bench_json) if bench_json else out / "bench_model.json", only=tuple(only),
        row_seeds=row_seeds, code_version=code_version())


__all__ = ["ROWS", "TABLES", "PAPER", "Settings", "code_version", "main", "make_settings", "mean_std", "paired_ci",
           "recipe", "run_table", "t975"]
