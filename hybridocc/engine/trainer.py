"""Training: AdamW + warm-up/cosine, clipping, bf16, accumulation, DDP, exact resume, failure handling.

Run folder: .lock (an exclusive fcntl.flock held by rank 0 while a train runs: a second train there, with
--resume or --force, is refused), config.yaml (resolved config, written once the run really starts: after
the model, the datasets and the start-up data check are ready; a folder holding a checkpoint of another
config is refused without --force; a config.yaml without any checkpoint is not a run yet: any train
command starts afresh there), checkpoints/step_NNNNNNNN.pt (model, AdamW, RNG states of every rank,
step/epoch/position in the epoch, counters; written atomically, the newest ``train.keep_last`` kept),
log.jsonl (kind = train | val | resume), tb/ (TensorBoard). A start that fails leaves a folder it created
removed. ``--resume`` takes the newest checkpoint that reads and fits; a corrupt newer one is reported on
stderr, renamed ``*.corrupt`` and skipped.

Start-up data check: the quick subset of ``hybridocc check-data`` (:func:`hybridocc.data.check.check_dataset`)
on the first ``train.check_samples`` training samples; errors refuse the start with one line each.

Exact resume: the data order is a function of (seed, epoch) and a checkpoint stores the position in the
epoch, the per-sample augmentation is a function of (seed, epoch, index), and the python / numpy / torch
(+ CUDA) RNG states are restored, so a run stopped at any checkpoint and resumed (same world size,
train.deterministic, same threads) ends bit-identical to an uninterrupted one (tests/engine).

Failures: a step whose loss or gradient norm is not finite (on any rank) is skipped (no optimizer update,
counted in ``skipped_steps``); ``train.max_nonfinite`` consecutive ones raise :class:`NonFiniteError`.
SIGTERM / SIGINT stop after the current step with a checkpoint (status "interrupted"), or, between the
micro-batches of an accumulated step, at once with the state after the last optimizer step (the group is
redone on resume); a second signal stops at once. A signal during start-up (before the loop) ends it with
:class:`~hybridocc.engine.signals.Interrupted` (exit code 3, a folder it created removed). A ``train.accumulate`` larger than the micro-batches of
an epoch is refused at start (no step could happen). ``hybridocc train`` exit codes: 0 finished, 3 interrupted (resume with --resume), 1 error
(NonFiniteError, RunFolderError, CheckpointError, DataCheckError, bad data), 2 config error, 130 a second
Ctrl-C (a second SIGTERM ends the process by the signal).
"""

from __future__ import annotations

import math
import os
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from hybridocc.config import Config, ConfigError, load_resolved, save_config, to_dict
from hybridocc.data.batch import OccBatch
from hybridocc.data.datasets import build_dataset, count_empty_lidar
from hybridocc.engine.checkpoint import (
    CheckpointError, checkpoint_path, first_line, latest_checkpoint, list_checkpoints, load_checkpoint, prune_checkpoints,
    rng_state, save_atomic, set_rng_state,
)
from hybridocc.engine.distributed import DistInfo, ResumableSampler, all_reduce_sum, barrier, init_distributed
from hybridocc.engine.evaluate import evaluate_model
from hybridocc.engine.loader import make_loader
from hybridocc.engine.logging import RunLogger
from hybridocc.engine.schedule import lr_factor
from hybridocc.engine.signals import Interrupted, StopFlag, interrupt_on_signals, received_count, received_since
from hybridocc.model.build import build_criterion, build_model
from hybridocc.ops.precision import warn_if_slow_bf16


class RunFolderError(RuntimeError):
    """The run folder holds a different (or any, without --resume) run."""


class NonFiniteError(RuntimeError):
    """Too many consecutive steps with a non-finite loss or gradient."""


class DataCheckError(RuntimeError):
    """The data check at the start of training found errors (one line each)."""

    multiline = True
    """The CLI prints every line of the message (one per problem)."""


@dataclass
class TrainOptions:
    resume: bool = False
    """Continue from the newest checkpoint in the run folder."""
    force: bool = False
    """Start over in a folder that holds another run (its checkpoints are deleted)."""
    progress: bool = True
    """Show a progress bar on rank 0."""
    inject_nonfinite: set[int] = field(default_factory=set)
    """Testing aid: optimizer steps (0-based) whose loss is replaced by NaN."""
    stop_after_steps: int = 0
    """Testing aid: behave as if SIGTERM arrived after this many steps of this invocation (0 = off)."""


@dataclass
class TrainResult:
    status: str
    """'finished' | 'interrupted'."""
    step: int
    epoch: int
    skipped_steps: int
    seconds: float
    samples_per_second: float
    last_checkpoint: str
    val_metrics: dict
    start_step: int = 0
    """The step this invocation started from (> 0 when it resumed a checkpoint)."""


@dataclass
class TrainState:
    """The counters a checkpoint stores and a resume restores."""

    step: int = 0
    """Optimizer steps done (skipped ones included)."""
    epoch: int = 0
    """Current epoch (0-based)."""
    batch_in_epoch: int = 0
    """Micro-batches of the current epoch already consumed (this rank)."""
    consecutive_nonfinite: int = 0
    """Non-finite steps in a row (reset by a good step)."""
    skipped_steps: int = 0
    """Steps skipped for a non-finite loss / gradient, in total."""
    empty_lidar_samples: int = 0
    """Training samples (all ranks) whose LiDAR sweep had no point: no depth supervision (logged as
    ``empty_lidar``)."""
    val_metrics: dict = field(default_factory=dict)
    """The newest validation metrics."""


# ------------------------------------------------------------------------------------------ run folder
def run_dir_decision(cfg: Config, run_dir: Path, opts: TrainOptions) -> tuple[str, str]:
    """Read-only look at the run folder -> ("fresh" | "restart" | "force" | "resume" | "error", message).

    What a training of ``cfg`` with ``opts`` would do with ``run_dir``: start there ("fresh"), remove a
    start's leftovers and start ("restart": files of a start that wrote no checkpoint, whatever the command
    and config), start over (``opts.force``), continue the run (``opts.resume`` and the same config up to
    :data:`BOOKKEEPING_KEYS`), or refuse ("error", with the one-line reason as message). The trainer decides
    with it at start-up; a launcher (the demo) calls it first to refuse in one line before any rank starts.
    Writes nothing."""
    cfg_path = run_dir / "config.yaml"
    has_ckpt = latest_checkpoint(run_dir) is not None
    if not has_ckpt:  # a config.yaml alone (a start that failed before its first checkpoint) is not a run yet
        return ("restart" if _run_leftovers(run_dir) else "fresh"), ""
    if opts.force:
        return "force", ""
    try:
        stored = load_resolved(cfg_path) if cfg_path.is_file() else None
    except Exception as exc:  # an unreadable / outdated config.yaml is "a different config"
        stored, why = None, f" ({exc})"
    else:
        why = "" if cfg_path.is_file() else f" (no {cfg_path.name} beside its checkpoints)"
    if stored is not None:
        diff = config_difference(stored, cfg, ignore=BOOKKEEPING_KEYS if opts.resume else ())
        if diff is None and not opts.resume:
            return "error", f"{run_dir}: already holds this run; pass --resume to continue it or --force to restart"
        if diff is None:
            return "resume", ""
        why = f": {diff}"
        if opts.resume:
            why += " (on --resume only " + ", ".join(".".join(k) for k in BOOKKEEPING_KEYS) + " may change)"
    return "error", (f"{run_dir}: holds a run with a different config ({cfg_path}){why}; "
                     "use another --out, or --force to start over there")


BOOKKEEPING_KEYS: tuple[tuple[str, ...], ...] = (
    ("train", "max_steps"), ("train", "epochs"), ("train", "log_every"), ("train", "val_every"),
    ("train", "ckpt_every"), ("train", "keep_last"), ("train", "max_nonfinite"), ("train", "threads"),
    ("train", "check_samples"), ("data", "num_workers"), ("eval", "max_samples"),
)
"""Config keys that ``--resume`` may change: how long the run goes on, how often it logs, validates and
checkpoints, how many checkpoints it keeps, its threads and loader workers, the start-up check and the
validation subset. Every other key is the recipe of the run and must stay as stored."""


def config_difference(stored: Config, wanted: Config, ignore: tuple[tuple[str, ...], ...] = ()) -> str | None:
    """The first key (in config order) whose value differs between ``stored`` and ``wanted``, as
    "KEY = A in the run, B now", or None if they agree on every key not in ``ignore``."""
    from hybridocc.limits import short_repr

    skip = {".".join(k) for k in ignore}

    def walk(a, b, prefix: str) -> str | None:
        if isinstance(a, dict) and isinstance(b, dict):
            for key in list(a) + [k for k in b if k not in a]:
                found = walk(a.get(key), b.get(key), f"{prefix}.{key}" if prefix else str(key))
                if found:
                    return found
            return None
        if prefix in skip or a == b:
            return None
        return f"{prefix} = {short_repr(a, 60)} in the run, {short_repr(b, 60)} now"

    return walk(to_dict(stored), to_dict(wanted), "")


def _run_leftovers(run_dir: Path) -> list[Path]:
    """The files a run leaves in its folder (config, log, TensorBoard events, checkpoints, temp files of
    an interrupted checkpoint write); the lock file and renamed ``*.corrupt`` checkpoints are not among
    them."""
    found = [run_dir / name for name in ("config.yaml", "log.jsonl") if (run_dir / name).is_file()]
    for folder, patterns in ((run_dir / "checkpoints", ("step_*.pt", ".*.tmp")),
                             (run_dir / "tb", ("events.out.tfevents.*",))):
        if folder.is_dir():
            found += [p for pattern in patterns for p in folder.glob(pattern) if p.is_file()]
    return found


def _clear_run(run_dir: Path) -> None:
    """Remove :func:`_run_leftovers` (a start over: nothing of the previous run's log or files stays)."""
    for path in _run_leftovers(run_dir):
        path.unlink(missing_ok=True)


class RunLock:
    """An exclusive ``fcntl.flock`` on ``<run>/.lock`` held by rank 0 for the whole of train(): a second
    train (``--resume`` or ``--force`` included) on a live run folder is refused before it touches anything.
    The lock file holds the holder's pid. The kernel drops the lock when the holder dies; DataLoader workers
    forked by a SIGKILLed holder keep it for a few more seconds, so a lock whose recorded holder is gone is
    waited for (up to ``wait_dead_s``)."""

    def __init__(self, run_dir: Path, wait_dead_s: float = 30.0):
        self.path = run_dir / ".lock"
        self.wait_dead_s = wait_dead_s
        self.fd: int | None = None

    def _holder(self) -> int:
        try:
            return int(self.path.read_text().split()[0])
        except (OSError, ValueError, IndexError):
            return 0

    def acquire(self) -> str:
        """Take the lock -> '' or the refusal message."""
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
        deadline = time.time() + self.wait_dead_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                pid = self._holder()
                if pid and not _alive(pid) and time.time() < deadline:
                    time.sleep(0.1)  # the holder is dead; its orphaned loader workers are exiting
                    continue
                os.close(fd)
                return (f"{self.path.parent}: another hybridocc train is running in this folder "
                        f"(pid {pid or '?'}, lock {self.path}); wait for it to end or use another --out")
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd
        return ""

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing the only descriptor of this process drops the flock
            self.fd = None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _prepare_run_dir(cfg: Config, run_dir: Path, opts: TrainOptions, info: DistInfo, lock: RunLock | None) -> bool:
    """Lock (rank 0) and guard the run folder; return True if training resumes from a checkpoint.

    Rank 0 decides (before anyone writes) and broadcasts, so every rank takes the same branch and a refusal
    is raised on every rank (no rank is left waiting in a collective).
    """
    decision: list = [None, None]
    if info.is_main:
        refused = lock.acquire() if lock is not None else ""
        decision = ["error", refused] if refused else list(run_dir_decision(cfg, run_dir, opts))
    if info.distributed:
        dist.broadcast_object_list(decision, src=0)
    kind, message = decision
    if kind == "error":
        raise RunFolderError(message)
    if kind in ("force", "restart") and info.is_main:
        _clear_run(run_dir)
    if kind == "resume" and info.is_main:  # a checkpoint write cut off by a kill: its temp file
        for tmp in (run_dir / "checkpoints").glob(".*.tmp"):
            tmp.unlink(missing_ok=True)
    return kind == "resume"


# --------------------------------------------------------------------------------------------- helpers
def _param_groups(model, cfg: Config):
    backbone_names = model.backbone_param_names()
    bb, rest = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (bb if name in backbone_names else rest).append(p)
    t = cfg.train
    return [
        {"params": bb, "lr": t.lr * t.backbone_lr_mult, "base_lr": t.lr * t.backbone_lr_mult, "name": "backbone"},
        {"params": rest, "lr": t.lr, "base_lr": t.lr, "name": "rest"},
    ]


def _adamw(groups: list[dict], t, device: torch.device) -> torch.optim.AdamW:
    """AdamW over ``groups``; the fused kernel (one pass over all parameters) on CPU and CUDA. On CPU it is
    3-4x faster than the default per-tensor loop for the demo's 260 parameter tensors (1 thread: 52 -> 15 ms
    per step); the update is the same formula (float rounding)."""
    params = [p for g in groups for p in g["params"]]
    fused = device.type in ("cpu", "cuda") and all(p.is_floating_point() for p in params)
    return torch.optim.AdamW(groups, lr=t.lr, weight_decay=t.weight_decay, fused=fused or None)


_IMPL_KEYS = ("fused", "foreach", "capturable", "differentiable")
"""Optimizer implementation switches that a restored state must not override (``load_optimizer_state``)."""


def load_optimizer_state(optimizer: torch.optim.Optimizer, state: dict) -> None:
    """``optimizer.load_state_dict(state)`` keeping this optimizer's implementation switches (``fused``,
    ``foreach``, ``capturable``, ``differentiable``): a checkpoint stores them per parameter group and would
    otherwise bring back the kernel of the code that wrote it (e.g. the per-tensor loop of a checkpoint from
    before the fused AdamW); the state (moments, step counts) and hyper-parameters come from ``state``."""
    keep = [{k: g[k] for k in _IMPL_KEYS if k in g} for g in optimizer.param_groups]
    optimizer.load_state_dict(state)
    for group, impl in zip(optimizer.param_groups, keep):
        group.update(impl)


def _gather_rng(info: DistInfo) -> list[dict]:
    state = rng_state()
    if not info.distributed:
        return [state]
    out: list = [None] * info.world_size
    dist.all_gather_object(out, state)
    return out


def set_deterministic(enabled: bool, device: torch.device) -> tuple[bool, bool]:
    """train.deterministic -> torch.use_deterministic_algorithms for this call of train(); returns the previous
    (mode, warn_only) to restore. CPU: strict. CUDA: warn_only (some CUDA kernels, e.g. index_add_, have no
    deterministic version) and cuBLAS' fixed workspace (CUBLAS_WORKSPACE_CONFIG) unless already set."""
    prev = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled())
    if enabled:
        if device.type == "cuda":
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True, warn_only=device.type == "cuda")
    return prev


def _seed_all(seed: int) -> None:
    """Seed python's, numpy's and torch's global RNGs (train.seed: "seed of every RNG")."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _all_reduce_named(values: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Sum named scalar tensors over the ranks in one all-reduce: the same names back, each the sum."""
    packed = torch.stack(list(values.values()))
    all_reduce_sum(packed)
    return dict(zip(values, packed.unbind()))


def _host_read(*groups: dict[str, torch.Tensor]) -> list[dict[str, float]]:
    """Named scalar tensors as Python floats in one device-to-host read (as float64): one name -> float
    dict per group, in the order given."""
    flat = [v.double() for group in groups for v in group.values()]
    values = iter(torch.stack(flat).tolist() if flat else [])
    return [{k: next(values) for k in group} for group in groups]


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


# --------------------------------------------------------------------------------------------- trainer
class Trainer:
    """One invocation of training: built once (run folder guarded, model, AdamW, datasets, sampler), then
    :meth:`fit` runs the loop made of :meth:`resume`, :meth:`train_step`, :meth:`save_checkpoint` and
    :meth:`validate`. ``state`` holds the counters a checkpoint stores."""

    def __init__(self, cfg: Config, run_dir: str | os.PathLike, data_root: str | None, opts: TrainOptions,
                 info: DistInfo):
        self.cfg, self.opts, self.info, self.run_dir = cfg, opts, info, Path(run_dir)
        self.lock = RunLock(self.run_dir) if info.is_main else None
        created = info.is_main and not self.run_dir.exists()
        self.created = created
        """This call created the run folder (a start that fails removes it)."""
        try:
            self._build(data_root)
        except BaseException:
            self._abandon(created)
            raise

    def _abandon(self, created: bool) -> None:
        """A start that failed: release the lock; remove the run folder if this call created it (it then
        holds only the lock file), so the corrected command starts as if nothing happened."""
        if self.lock is not None and self.lock.fd is not None:
            self.lock.release()
            if created:
                self.lock.path.unlink(missing_ok=True)
                try:
                    self.run_dir.rmdir()
                except OSError:
                    pass

    def _build(self, data_root: str | None) -> None:
        cfg, opts, info, t = self.cfg, self.opts, self.info, self.cfg.train
        self.resuming = _prepare_run_dir(cfg, self.run_dir, opts, info, self.lock)
        barrier()

        _seed_all(t.seed)  # identical init on every rank (DDP also broadcasts rank 0's)
        self.model = build_model(cfg).to(info.device)
        warn_if_slow_bf16("train.bf16", info.device, t.bf16)
        self.criterion = build_criterion(cfg)
        self.optimizer = _adamw(_param_groups(self.model, cfg), t, info.device)
        _seed_all(t.seed + 7919 * info.rank)  # per-rank streams for ray sampling / dropout

        self.train_set = build_dataset(cfg, "train", data_root)
        self.val_set = build_dataset(cfg, "val", data_root)
        self._check_data(data_root)
        self.sampler = ResumableSampler(len(self.train_set), info.rank, info.world_size, shuffle=True, seed=t.seed)
        self.batches_per_epoch = math.ceil(self.sampler.per_epoch() / t.batch_size)
        if t.accumulate > self.batches_per_epoch:
            raise ConfigError(
                f"train.accumulate = {t.accumulate} exceeds the {self.batches_per_epoch} micro-batch(es) of an epoch "
                f"({self.sampler.per_epoch()} training sample(s) per process / train.batch_size = {t.batch_size}): "
                f"no optimizer step could ever happen; set train.accumulate <= {self.batches_per_epoch} "
                "or lower train.batch_size")
        steps_per_epoch = self.batches_per_epoch // t.accumulate
        self.total_steps = t.max_steps if t.max_steps > 0 else t.epochs * steps_per_epoch

        self.state = TrainState()
        self.restored_finished = False
        """The checkpoint resumed from is a finished run's final one."""
        self.start_step = 0
        self.last_ckpt = ""
        self.ddp_model = self.model
        self.logger: RunLogger | None = None
        self.stop = StopFlag()
        self.bar = None
        self.t0, self.samples_seen, self.invocation_steps = time.time(), 0, 0
        self._accum: dict[str, torch.Tensor] = {}
        """Loss terms of the current step, float64 device tensors (sum over micro-batches of term / accumulate)."""
        self._nonfinite: torch.Tensor | None = None
        """Non-finite micro-batch losses of the current step on this rank (0-d device tensor)."""
        self._empty_lidar = 0
        """Samples with an empty LiDAR sweep in the current step on this rank."""

    def _check_data(self, data_root: str | None) -> None:
        """The cheap subset of ``hybridocc check-data`` on the first ``train.check_samples`` training samples
        (rank 0, broadcast): errors refuse the start with the report's lines, warnings are printed."""
        n = self.cfg.train.check_samples
        try:
            from hybridocc.data.check import check_dataset
        except ImportError:
            return
        result: list = [None]
        if self.info.is_main and n > 0:
            rngs = rng_state()  # the check must not shift the training's random streams
            report = check_dataset(self.cfg, data_root, "train", max_samples=n, quick=True, dataset=self.train_set)
            set_rng_state(rngs)
            for w in report.warnings:
                print(f"warning: {w}", file=sys.stderr)
            result = [list(report.errors)]
        if self.info.distributed:
            dist.broadcast_object_list(result, src=0)
        if result[0]:
            errors = result[0]
            raise DataCheckError(f"the data check of the first {n} training samples found {len(errors)} problem(s) "
                                 "(hybridocc check-data checks every sample):\n" + "\n".join(f"  {e}" for e in errors))

    # ------------------------------------------------------------------------------------- pieces
    def _restore(self, ckpt_file: Path) -> None:
        """Weights, AdamW, counters and this rank's RNG states from ``ckpt_file`` (CheckpointError if it
        cannot be read or does not fit)."""
        info, st = self.info, self.state
        ckpt = load_checkpoint(ckpt_file, map_location=info.device)
        try:
            self.model.load_state_dict(ckpt["model"])
            load_optimizer_state(self.optimizer, ckpt["optimizer"])
            counters = (int(ckpt["step"]), int(ckpt["epoch"]), int(ckpt["batch_in_epoch"]),
                        int(ckpt["consecutive_nonfinite"]), int(ckpt["skipped_steps"]))
            rngs = ckpt["rng"]
            rng = rngs[info.rank] if info.rank < len(rngs) else rngs[0]
        except (KeyError, IndexError, TypeError, RuntimeError, ValueError) as exc:
            raise CheckpointError(f"{ckpt_file}: cannot resume from it ({type(exc).__name__}: "
                                  f"{first_line(exc)})") from None
        st.step, st.epoch, st.batch_in_epoch, st.consecutive_nonfinite, st.skipped_steps = counters
        st.val_metrics = dict(ckpt.get("val_metrics", {}))
        self.restored_finished = bool(ckpt.get("finished", False))
        st.empty_lidar_samples = int(ckpt.get("empty_lidar_samples", 0))
        saved_world = int(ckpt.get("world_size", info.world_size))
        if saved_world != info.world_size and info.is_main:
            print(f"warning: {ckpt_file} was written by {saved_world} processes, resuming with {info.world_size}: "
                  "the data order of the current epoch is not continued exactly", file=sys.stderr)
        set_rng_state(rng)

    def resume(self) -> None:
        """Load the newest checkpoint that reads and fits (a corrupt newer one is reported, renamed to
        ``*.corrupt`` and skipped); cut the log back to its step."""
        info, run_dir, st = self.info, self.run_dir, self.state
        bad: list[tuple[Path, CheckpointError]] = []
        for ckpt_file in reversed(list_checkpoints(run_dir)):
            try:
                self._restore(ckpt_file)
                break
            except CheckpointError as exc:
                bad.append((ckpt_file, exc))
        else:
            raise bad[0][1] if bad else CheckpointError(f"{run_dir}: no checkpoint to resume from")
        barrier()  # every rank has read its checkpoint before rank 0 renames the bad ones
        if bad and info.is_main:
            for path, exc in bad:
                print(f"warning: {exc}; resuming from the previous checkpoint {ckpt_file} instead "
                      f"({path.name} renamed to {path.name}.corrupt)", file=sys.stderr)
                os.replace(path, path.with_name(path.name + ".corrupt"))
        self.last_ckpt = str(ckpt_file)
        if self.restored_finished and st.step >= self.total_steps:
            return  # the run is complete (final validation and checkpoint done): nothing to redo or log
        # An epoch-end checkpoint is written before that epoch's validation, which runs again on resume.
        self.logger.truncate_after(st.step, drop_at_step=("val",) if st.batch_in_epoch >= self.batches_per_epoch else ())
        self.logger.log("resume", st.step, epoch=st.epoch, batch_in_epoch=st.batch_in_epoch, checkpoint=str(ckpt_file),
                        world_size=info.world_size, **({"skipped_corrupt": [str(p) for p, _ in bad]} if bad else {}))

    def _needs_unused_search(self) -> bool:
        """DDP's ``find_unused_parameters`` for this run, decided by a probe rather than a rule over the
        config switches: True where one training step leaves a trainable parameter without a gradient on
        some rank (the names printed once, by rank 0), else False (no graph search per step, no torch warning).

        One step shows it: the model's data-dependent shortcuts (a sparse level without queries, an attention
        without a visible (query, camera) pair, the projected-feature head without voxels) keep their
        parameters in the graph with zero gradients (:mod:`hybridocc.ops.graph`), so what stays unused comes
        from the configuration (e.g. the no-Transformer ablation never reads the FPN's finest map). The
        probe is one forward + backward of the bare model on this rank's first batch of the epoch
        (:func:`~hybridocc.model.diagnostics.unused_parameters`); it restores RNG states, buffers, counters
        and gradients, so the training that follows is bit-identical to one without it."""
        from itertools import islice

        from hybridocc.data.batch import collate
        from hybridocc.model.diagnostics import unused_parameters

        t, st, info = self.cfg.train, self.state, self.info
        rngs = rng_state()  # the samples' loading must not shift the training's random streams either
        try:
            self.sampler.set_epoch(st.epoch)  # _run_epoch sets the epoch, position and dataset epoch again
            self.sampler.set_start(0)
            if hasattr(self.train_set, "set_epoch"):
                self.train_set.set_epoch(st.epoch)
            first = list(islice(iter(self.sampler), t.batch_size))
            batch = collate([self.train_set[i] for i in first]).to(info.device)
            missing = unused_parameters(self.model, self.criterion, batch, bf16=t.bf16)
        finally:
            set_rng_state(rngs)
        every: list = [None] * info.world_size
        dist.all_gather_object(every, missing)
        names = sorted(set().union(*every))
        if names and info.is_main:
            shown = ", ".join(names[:8]) + (f", ... ({len(names) - 8} more)" if len(names) > 8 else "")
            print(f"DDP: find_unused_parameters=True: this configuration leaves {len(names)} trainable "
                  f"parameter(s) without a gradient in a training step: {shown}", flush=True)
        return bool(names)

    def forward_backward(self, batch: OccBatch, sync: bool) -> None:
        """One micro-batch: forward (bf16 autocast if asked), loss, backward of loss / accumulate; the loss
        terms and a non-finite flag are accumulated as device tensors for the step (no host read here).

        A non-finite loss is backpropagated like any other: its NaN / inf gradients are never applied, since
        :meth:`train_step` sees the flag (summed over the ranks) and skips the step on every rank."""
        info, t = self.info, self.cfg.train
        ctx = self.ddp_model.no_sync() if (info.distributed and not sync) else _null()
        with ctx:
            with torch.autocast(info.device.type, dtype=torch.bfloat16, enabled=t.bf16):
                output = self.ddp_model(batch)
            terms = self.criterion(output, batch)
            loss = terms["total"].float()
            if self.state.step in self.opts.inject_nonfinite:
                loss = loss * float("nan")
            (loss / t.accumulate).backward()
        bad = (~torch.isfinite(loss.detach())).to(torch.float32)
        self._nonfinite = bad if self._nonfinite is None else self._nonfinite + bad
        self._empty_lidar += count_empty_lidar(batch.meta)
        for k, v in terms.items():  # float64 sums of v / accumulate, as summing Python floats would give
            part = v.detach().double() / t.accumulate
            self._accum[k] = part if k not in self._accum else self._accum[k] + part
        self.samples_seen += batch.batch_size * info.world_size

    def _reset_step(self) -> None:
        """Empty the per-step accumulators (loss terms, non-finite flag, empty-LiDAR count of this rank)."""
        self._accum, self._nonfinite, self._empty_lidar = {}, None, 0

    def _read_terms(self) -> dict[str, float]:
        """The step's accumulated loss terms as Python floats (one host read)."""
        return _host_read(self._accum)[0]

    def train_step(self) -> float:
        """The optimizer step after ``train.accumulate`` micro-batches: scheduled lr, clipping, AdamW unless
        the loss / gradient norm is non-finite (then skipped and counted); logs it. Returns the grad norm.

        One host read per step: the gradient norm and the non-finite flag (and, on a log step, the loss
        terms; with a progress bar, the total) come back together."""
        t, st, info = self.cfg.train, self.state, self.info
        factor = lr_factor(st.step, self.total_steps, t.warmup_steps, t.warmup_ratio, t.min_lr_ratio)
        for g in self.optimizer.param_groups:
            g["lr"] = g["base_lr"] * factor
        params = [p for p in self.model.parameters() if p.grad is not None]
        if params:
            norm = torch.nn.utils.clip_grad_norm_(params, t.grad_clip if t.grad_clip > 0 else float("inf"))
        else:
            norm = torch.zeros((), device=info.device)
        stats = {"grad_norm": norm.detach(),
                 "nonfinite": self._nonfinite if self._nonfinite is not None else torch.zeros((), device=info.device)}
        if info.distributed:  # non-finite micro-batches and empty LiDAR sweeps, summed over the ranks
            stats.update(_all_reduce_named({
                "nonfinite": stats["nonfinite"],
                "empty_lidar": torch.full((), float(self._empty_lidar), device=info.device)}))
        will_log = (st.step + 1) % t.log_every == 0 or st.step + 1 == 1
        keys = list(self._accum) if will_log else (["total"] if self.bar is not None and "total" in self._accum else [])
        stat, read = _host_read(stats, {k: self._accum[k] for k in keys})  # the step's one host read
        gnorm = stat["grad_norm"] if stat["nonfinite"] == 0 else float("nan")
        st.empty_lidar_samples += int(stat["empty_lidar"]) if info.distributed else self._empty_lidar
        if math.isfinite(gnorm):
            self.optimizer.step()
            st.consecutive_nonfinite = 0
        else:
            st.skipped_steps += 1
            st.consecutive_nonfinite += 1
        self.optimizer.zero_grad(set_to_none=True)
        st.step += 1
        self.invocation_steps += 1
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(loss=f"{read.get('total', float('nan')):.3f}", ep=st.epoch, skip=st.skipped_steps)
        if will_log or not math.isfinite(gnorm):
            terms = read if will_log else self._read_terms()  # a non-finite step off the log schedule: read now
            if stat["nonfinite"] != 0:
                terms = {"nonfinite": 1.0, **terms}
            self.logger.log("train", st.step, epoch=st.epoch, lr=t.lr * factor, grad_norm=gnorm, skipped=st.skipped_steps,
                            empty_lidar=st.empty_lidar_samples,
                            samples_per_s=self.samples_seen / max(time.time() - self.t0, 1e-9), **terms)
        self._reset_step()
        if st.consecutive_nonfinite >= t.max_nonfinite:
            raise NonFiniteError(
                f"stopping: {st.consecutive_nonfinite} consecutive steps had a non-finite loss or gradient "
                f"(step {st.step}); the last good checkpoint is {self.last_ckpt or 'none'}")
        return gnorm

    def save_checkpoint(self, finished: bool = False) -> str:
        """Checkpoint of the current state (rank 0 writes, every rank's RNG states in it); keep_last pruning.
        ``finished``: the final checkpoint, after the final validation (a resume of it does nothing)."""
        info, st = self.info, self.state
        rngs = _gather_rng(info)
        path = checkpoint_path(self.run_dir, st.step)
        if info.is_main:
            save_atomic({
                "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": {"kind": "warmup_cosine", "step": st.step, "total_steps": self.total_steps},
                "rng": rngs, "step": st.step, "epoch": st.epoch, "batch_in_epoch": st.batch_in_epoch,
                "consecutive_nonfinite": st.consecutive_nonfinite, "skipped_steps": st.skipped_steps,
                "empty_lidar_samples": st.empty_lidar_samples,
                "config": to_dict(self.cfg), "val_metrics": st.val_metrics, "world_size": info.world_size,
                "finished": finished,
            }, path)
            prune_checkpoints(self.run_dir, self.cfg.train.keep_last)
        self.last_ckpt = str(path)  # on every rank (rank 0 wrote it; the barrier makes it visible)
        barrier()
        return self.last_ckpt

    def validate(self) -> dict:
        """Evaluate on the val split (sharded over ranks), log it, back to train mode."""
        st = self.state
        st.val_metrics = evaluate_model(self.model, self.val_set, self.cfg, self.info, progress=False)
        scalars = {k: v for k, v in st.val_metrics.items() if isinstance(v, (int, float))}
        for key in ("above_ground", "non_ground"):  # the geometry above the ground, as <key>_iou
            part = st.val_metrics.get(key)
            if isinstance(part, dict) and isinstance(part.get("iou"), (int, float)):
                scalars[f"{key}_iou"] = part["iou"]
        self.logger.log("val", st.step, **scalars)
        self.model.train()
        return st.val_metrics

    def _stop_requested(self) -> bool:
        """SIGTERM / SIGINT (or the stop_after_steps testing aid) on any rank -> every rank stops."""
        opts = self.opts
        local = self.stop.requested or (opts.stop_after_steps and self.invocation_steps >= opts.stop_after_steps)
        if not self.info.distributed:  # nothing to agree on: no tensor, no host read
            return bool(local)
        want = torch.tensor([float(local)], device=self.info.device)
        all_reduce_sum(want)
        return want.item() > 0

    def result(self, status: str) -> TrainResult:
        st, secs = self.state, time.time() - self.t0
        return TrainResult(status, st.step, st.epoch, st.skipped_steps, secs, self.samples_seen / max(secs, 1e-9),
                           self.last_ckpt, dict(st.val_metrics), self.start_step)

    # ---------------------------------------------------------------------------------------- loop
    def _run_epoch(self) -> bool:
        """The rest of the current epoch (or up to max_steps); True if a stop was requested (checkpointed)."""
        t, st = self.cfg.train, self.state
        self.sampler.set_epoch(st.epoch)
        if hasattr(self.train_set, "set_epoch"):
            self.train_set.set_epoch(st.epoch)
        self.sampler.set_start(st.batch_in_epoch * t.batch_size)
        micro = 0
        group_start: tuple[int, dict] | None = None
        self._reset_step()
        self.optimizer.zero_grad(set_to_none=True)
        for batch in make_loader(self.train_set, self.sampler, t.batch_size, self.cfg.data.num_workers,
                                 t.seed * 1000 + st.epoch):
            if micro == 0 and t.accumulate > 1:  # where a stop inside this accumulation group rewinds to
                group_start = (st.batch_in_epoch, rng_state())
            st.batch_in_epoch += 1
            micro += 1
            sync = micro == t.accumulate
            self.forward_backward(batch.to(self.info.device), sync)
            if not sync:
                if self._stop_requested():
                    self._stop_inside_group(group_start)
                    return True
                continue
            micro = 0
            self.train_step()
            if t.val_every and st.step % t.val_every == 0 and st.step < self.total_steps:
                self.validate()
            stop = self._stop_requested()
            if (t.ckpt_every and st.step % t.ckpt_every == 0) or stop:
                self.save_checkpoint()
            if stop:
                return True
            if st.step >= self.total_steps:
                break
        return False

    def _stop_inside_group(self, group_start: tuple[int, dict] | None) -> None:
        """A stop between two micro-batches of one optimizer step: the partial gradients are dropped and the
        position and RNG states go back to the start of the accumulation group, so the checkpoint is the state
        after the last optimizer step and a resume redoes the group exactly."""
        st = self.state
        if group_start is not None:
            st.batch_in_epoch = group_start[0]
            set_rng_state(group_start[1])
        self._reset_step()
        self.optimizer.zero_grad(set_to_none=True)
        self.save_checkpoint()

    def fit(self) -> TrainResult:
        """Resume if asked, train to the end (or a stop request), validate and checkpoint."""
        t, info, st = self.cfg.train, self.info, self.state
        self.stop.install()  # from here a stop signal ends the run at the next safe point
        try:
            self.logger = RunLogger(self.run_dir, enabled=info.is_main)
        except BaseException:
            self.stop.restore()
            if self.lock is not None:
                self.lock.release()
            raise
        prev_deterministic = set_deterministic(t.deterministic, info.device)
        prev_threads = torch.get_num_threads()
        if t.threads > 0:
            torch.set_num_threads(t.threads)
        discard = False
        try:
            if self.resuming:
                self.resume()
                if self.restored_finished and st.step >= self.total_steps:
                    self.start_step = st.step
                    return self.result("finished")
            if info.is_main:  # the run really starts: only now the folder is marked as holding it
                save_config(self.cfg, self.run_dir / "config.yaml")
            self.start_step = st.step
            if info.distributed:  # the unused-parameter search only where the configuration needs it
                self.ddp_model = torch.nn.parallel.DistributedDataParallel(
                    self.model, device_ids=[info.device.index] if info.device.type == "cuda" else None,
                    find_unused_parameters=self._needs_unused_search())
            self.last_ckpt = str(latest_checkpoint(self.run_dir) or "")
            if self.opts.progress and info.is_main:
                from tqdm import tqdm

                self.bar = tqdm(total=self.total_steps, initial=st.step, desc="train", dynamic_ncols=True, smoothing=0.1)
            self.t0, self.samples_seen, self.invocation_steps = time.time(), 0, 0
            self.model.train()
            if self._stop_requested():  # a signal during the resume or the first writes
                discard = not self.resuming  # nothing was trained: the folder holds no run
                return self.result("interrupted")
            while st.step < self.total_steps:
                if self._run_epoch():
                    return self.result("interrupted")
                if st.batch_in_epoch >= self.batches_per_epoch:  # epoch done (not max_steps reached mid-epoch)
                    st.epoch += 1
                    st.batch_in_epoch = 0
                    if not t.val_every and st.step < self.total_steps:
                        self.validate()
                    if not t.ckpt_every and st.step < self.total_steps:  # the final save follows
                        self.save_checkpoint()
            self.validate()
            self.save_checkpoint(finished=True)
            if st.empty_lidar_samples and info.is_main:
                print(f"warning: {st.empty_lidar_samples} training sample(s) had an empty LiDAR sweep (no depth "
                      "supervision for them; counted as empty_lidar in log.jsonl)", file=sys.stderr)
            return self.result("finished")
        finally:
            self.stop.restore()
            if self.bar is not None:
                self.bar.close()
            self.logger.close()
            torch.use_deterministic_algorithms(prev_deterministic[0], warn_only=prev_deterministic[1])
            torch.set_num_threads(prev_threads)
            if self.lock is not None:
                self.lock.release()
            if discard and info.is_main:
                self._discard_start()

    def _discard_start(self) -> None:
        """A fresh start stopped before its first step: its files go (config, log, events), and the folder
        too if this call created it, so the folder is as before the command."""
        _clear_run(self.run_dir)
        if self.created:
            for path in (self.run_dir / "tb", self.run_dir / "checkpoints"):
                try:
                    path.rmdir()
                except OSError:
                    pass
            (self.run_dir / ".lock").unlink(missing_ok=True)
            try:
                self.run_dir.rmdir()
            except OSError:
                pass


def train(cfg: Config, run_dir: str | os.PathLike, data_root: str | None = None,
          opts: TrainOptions | None = None, info: DistInfo | None = None) -> TrainResult:
    """Train ``cfg`` into ``run_dir`` (config.yaml, checkpoints/, log.jsonl, tb/, val metrics)."""
    opts = opts or TrainOptions()
    info = info or init_distributed()
    seen = received_count()
    trainer: Trainer | None = None
    try:
        with interrupt_on_signals():  # a stop during start-up: Interrupted, and a folder it created is removed
            trainer = Trainer(cfg, run_dir, data_root, opts, info)
            signum = received_since(seen)
            if signum is not None:  # the signal's exception was swallowed inside a library call
                raise Interrupted(signum)
    except Interrupted:
        if trainer is not None:  # built, then stopped before training: undo the start as a failed build does
            trainer._abandon(trainer.created)
        raise
    return trainer.fit()
