"""Training: AdamW + warm-up/cosine, clipping, bf16, accumulation, DDP, exact resume, failure handling.

Run folder: config.yaml (resolved config; a folder holding another config is refused without --force),
checkpoints/step_NNNNNNNN.pt (model, AdamW, RNG states of every rank, step/epoch/position in the epoch,
counters; written atomically, the newest ``train.keep_last`` kept), log.jsonl (kind = train | val | resume),
tb/ (TensorBoard).

Exact resume: the data order is a function of (seed, epoch) and a checkpoint stores the position in the
epoch, the per-sample augmentation is a function of (seed, epoch, index), and the python / numpy / torch
(+ CUDA) RNG states are restored, so a run stopped at any checkpoint and resumed (same world size,
train.deterministic, same threads) ends bit-identical to an uninterrupted one (tests/engine).

Failures: a step whose loss or gradient norm is not finite (on any rank) is skipped (no optimizer update,
counted in ``skipped_steps``); ``train.max_nonfinite`` consecutive ones raise :class:`NonFiniteError`.
SIGTERM / SIGINT stop after the current step with a checkpoint (status "interrupted"); a second signal
stops at once. ``hybridocc train`` exit codes: 0 finished, 3 interrupted (resume with --resume), 1 error
(NonFiniteError, RunFolderError, CheckpointError, bad data), 2 config error, 130 a second Ctrl-C (a second
SIGTERM ends the process by the signal).
"""

from __future__ import annotations

import math
import os
import random
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from hybridocc.config import Config, config_hash, load_resolved, save_config, to_dict
from hybridocc.data.batch import OccBatch, collate
from hybridocc.data.datasets import build_dataset
from hybridocc.engine.checkpoint import (
    CheckpointError, checkpoint_path, latest_checkpoint, load_checkpoint, prune_checkpoints, rng_state, save_atomic, set_rng_state,
)
from hybridocc.engine.distributed import DistInfo, ResumableSampler, all_reduce_sum, barrier, init_distributed
from hybridocc.engine.evaluate import evaluate_model
from hybridocc.engine.loader import make_loader
from hybridocc.engine.logging import RunLogger
from hybridocc.engine.schedule import lr_factor
from hybridocc.model.build import build_criterion, build_model


class RunFolderError(RuntimeError):
    """The run folder holds a different (or any, without --resume) run."""


class NonFiniteError(RuntimeError):
    """Too many consecutive steps with a non-finite loss or gradient."""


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


def _run_dir_decision(cfg: Config, run_dir: Path, opts: TrainOptions) -> tuple[str, str]:
    """Read-only look at the run folder -> ("fresh" | "force" | "resume" | "error", error message)."""
    cfg_path = run_dir / "config.yaml"
    has_ckpt = latest_checkpoint(run_dir) is not None
    if not (cfg_path.is_file() or has_ckpt):
        return "fresh", ""
    if opts.force:
        return "force", ""
    try:
        same = cfg_path.is_file() and config_hash(load_resolved(cfg_path)) == config_hash(cfg)
    except Exception as exc:  # an unreadable / outdated config.yaml is "a different config"
        same = False
        why = f" ({exc})"
    else:
        why = ""
    if not same:
        return "error", (f"{run_dir}: holds a run with a different config ({cfg_path}){why}; "
                         "use another --out, or --force to start over there")
    if not opts.resume:
        return "error", f"{run_dir}: already holds this run; pass --resume to continue it or --force to restart"
    return ("resume" if has_ckpt else "fresh"), ""


def _prepare_run_dir(cfg: Config, run_dir: Path, opts: TrainOptions, info: DistInfo) -> bool:
    """Guard the run folder; return True if training resumes from a checkpoint.

    Rank 0 decides (before anyone writes) and broadcasts, so every rank takes the same branch and a refusal
    is raised on every rank (no rank is left waiting in a collective).
    """
    decision = list(_run_dir_decision(cfg, run_dir, opts)) if info.is_main else [None, None]
    if info.distributed:
        dist.broadcast_object_list(decision, src=0)
    kind, message = decision
    if kind == "error":
        raise RunFolderError(message)
    if kind == "force" and info.is_main:
        for p in (run_dir / "checkpoints").glob("*.pt"):
            p.unlink()
        for p in (run_dir / "checkpoints").glob(".*.tmp"):
            p.unlink()
        for name in ("log.jsonl", "config.yaml"):
            (run_dir / name).unlink(missing_ok=True)
    return kind == "resume"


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


def _gather_rng(info: DistInfo) -> list[dict]:
    state = rng_state()
    if not info.distributed:
        return [state]
    out: list = [None] * info.world_size
    dist.all_gather_object(out, state)
    return out


def _set_deterministic(enabled: bool, device: torch.device) -> tuple[bool, bool]:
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


def _unwrap(model):
    return model.module if hasattr(model, "module") else model


class _StopFlag:
    """SIGTERM / SIGINT -> stop after the current optimizer step (with a checkpoint); a second signal
    restores the previous handler and re-delivers the signal (Ctrl-C twice stops at once)."""

    def __init__(self):
        self.requested = False
        self._old = {}

    def install(self):
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                self._old[sig] = signal.signal(sig, self._handler)
            except ValueError:  # not the main thread
                pass

    def _handler(self, signum, frame):
        if self.requested:
            self.restore()
            signal.raise_signal(signum)
            return
        self.requested = True

    def restore(self):
        for sig, old in self._old.items():
            signal.signal(sig, old)


def train(cfg: Config, run_dir: str | os.PathLike, data_root: str | None = None,
          opts: TrainOptions | None = None, info: DistInfo | None = None) -> TrainResult:
    """Train ``cfg`` into ``run_dir`` (config.yaml, checkpoints/, log.jsonl, tb/, val metrics)."""
    opts = opts or TrainOptions()
    info = info or init_distributed()
    run_dir = Path(run_dir)
    t = cfg.train
    resuming = _prepare_run_dir(cfg, run_dir, opts, info)
    if info.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, run_dir / "config.yaml")
    barrier()

    _seed_all(t.seed)  # identical init on every rank (DDP also broadcasts rank 0's)
    model = build_model(cfg).to(info.device)
    criterion = build_criterion(cfg)
    optimizer = torch.optim.AdamW(_param_groups(model, cfg), lr=t.lr, weight_decay=t.weight_decay)
    _seed_all(t.seed + 7919 * info.rank)  # per-rank streams for ray sampling / dropout

    train_set = build_dataset(cfg, "train", data_root)
    val_set = build_dataset(cfg, "val", data_root)
    sampler = ResumableSampler(len(train_set), info.rank, info.world_size, shuffle=True, seed=t.seed)
    batches_per_epoch = math.ceil(sampler.per_epoch() / t.batch_size)
    steps_per_epoch = max(1, batches_per_epoch // t.accumulate)
    total_steps = t.max_steps if t.max_steps > 0 else t.epochs * steps_per_epoch

    step, epoch, batch_in_epoch, consecutive_bad, skipped = 0, 0, 0, 0, 0
    val_metrics: dict = {}
    logger = RunLogger(run_dir, enabled=info.is_main)
    stop = _StopFlag()
    bar = None
    prev_deterministic = _set_deterministic(t.deterministic, info.device)
    prev_threads = torch.get_num_threads()
    if t.threads > 0:
        torch.set_num_threads(t.threads)
    try:
        if resuming:
            ckpt_file = latest_checkpoint(run_dir)
            ckpt = load_checkpoint(ckpt_file, map_location=info.device)
            try:
                model.load_state_dict(ckpt["model"])
                optimizer.load_state_dict(ckpt["optimizer"])
                step, epoch, batch_in_epoch = int(ckpt["step"]), int(ckpt["epoch"]), int(ckpt["batch_in_epoch"])
                consecutive_bad, skipped = int(ckpt["consecutive_nonfinite"]), int(ckpt["skipped_steps"])
                rngs = ckpt["rng"]
            except (KeyError, RuntimeError, ValueError) as exc:
                raise CheckpointError(f"{ckpt_file}: cannot resume from it ({type(exc).__name__}: "
                                      f"{str(exc).splitlines()[0][:200]})") from None
            val_metrics = dict(ckpt.get("val_metrics", {}))
            saved_world = int(ckpt.get("world_size", info.world_size))
            if saved_world != info.world_size and info.is_main:
                print(f"warning: {ckpt_file} was written by {saved_world} processes, resuming with {info.world_size}: "
                      "the data order of the current epoch is not continued exactly", file=sys.stderr)
            set_rng_state(rngs[info.rank] if info.rank < len(rngs) else rngs[0])
            # An epoch-end checkpoint is written before that epoch's validation, which runs again on resume.
            logger.truncate_after(step, drop_at_step=("val",) if batch_in_epoch >= batches_per_epoch else ())
            logger.log("resume", step, epoch=epoch, batch_in_epoch=batch_in_epoch, checkpoint=str(ckpt_file),
                       world_size=info.world_size)
        start_step = step

        ddp_model = model
        if info.distributed:
            ddp_model = torch.nn.parallel.DistributedDataParallel(
                model, device_ids=[info.device.index] if info.device.type == "cuda" else None,
                find_unused_parameters=True)

        stop.install()
        last_ckpt = str(latest_checkpoint(run_dir) or "")
        if opts.progress and info.is_main:
            from tqdm import tqdm

            bar = tqdm(total=total_steps, initial=step, desc="train", dynamic_ncols=True, smoothing=0.1)

        def save(at_epoch: int, at_batch: int) -> str:
            nonlocal last_ckpt
            rngs = _gather_rng(info)
            path = checkpoint_path(run_dir, step)
            if info.is_main:
                save_atomic({
                    "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                    "scheduler": {"kind": "warmup_cosine", "step": step, "total_steps": total_steps},
                    "rng": rngs, "step": step, "epoch": at_epoch, "batch_in_epoch": at_batch,
                    "consecutive_nonfinite": consecutive_bad, "skipped_steps": skipped,
                    "config": to_dict(cfg), "val_metrics": val_metrics, "world_size": info.world_size,
                }, path)
                prune_checkpoints(run_dir, t.keep_last)
            last_ckpt = str(path)  # on every rank (rank 0 wrote it; the barrier makes it visible)
            barrier()
            return last_ckpt

        def validate() -> dict:
            nonlocal val_metrics
            val_metrics = evaluate_model(model, val_set, cfg, info, progress=False)
            logger.log("val", step, **{k: v for k, v in val_metrics.items() if isinstance(v, (int, float))})
            model.train()
            return val_metrics

        t0, samples_seen, invocation_steps = time.time(), 0, 0

        def done(status: str) -> TrainResult:
            return _result(status, step, epoch, skipped, t0, samples_seen, last_ckpt, val_metrics, start_step)

        status = "finished"
        model.train()
        while step < total_steps:
            sampler.set_epoch(epoch)
            if hasattr(train_set, "set_epoch"):
                train_set.set_epoch(epoch)
            sampler.set_start(batch_in_epoch * t.batch_size)
            micro, accum_terms = 0, {}
            optimizer.zero_grad(set_to_none=True)
            for batch in make_loader(train_set, sampler, t.batch_size, cfg.data.num_workers, t.seed * 1000 + epoch):
                batch: OccBatch = batch.to(info.device)
                batch_in_epoch += 1
                micro += 1
                sync = micro == t.accumulate
                ctx = ddp_model.no_sync() if (info.distributed and not sync) else _null()
                with ctx:
                    with torch.autocast(info.device.type, dtype=torch.bfloat16, enabled=t.bf16):
                        output = ddp_model(batch)
                    terms = criterion(output, batch)
                    loss = terms["total"].float()
                    if step in opts.inject_nonfinite:
                        loss = loss * float("nan")
                    finite = torch.tensor([float(torch.isfinite(loss))], device=info.device)
                    all_reduce_sum(finite)
                    if finite.item() == info.world_size:
                        (loss / t.accumulate).backward()
                    else:
                        accum_terms["nonfinite"] = 1.0
                for k, v in terms.items():
                    accum_terms[k] = accum_terms.get(k, 0.0) + float(v.detach()) / t.accumulate
                samples_seen += batch.batch_size * info.world_size
                if not sync:
                    continue
                # ------------------------------------------------------------ optimizer step
                micro = 0
                factor = lr_factor(step, total_steps, t.warmup_steps, t.warmup_ratio, t.min_lr_ratio)
                for g in optimizer.param_groups:
                    g["lr"] = g["base_lr"] * factor
                params = [p for p in model.parameters() if p.grad is not None]
                if "nonfinite" in accum_terms:
                    gnorm = float("nan")
                else:
                    gnorm = float(torch.nn.utils.clip_grad_norm_(params, t.grad_clip if t.grad_clip > 0 else float("inf")))
                if math.isfinite(gnorm):
                    optimizer.step()
                    consecutive_bad = 0
                else:
                    skipped += 1
                    consecutive_bad += 1
                optimizer.zero_grad(set_to_none=True)
                step += 1
                invocation_steps += 1
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{accum_terms.get('total', float('nan')):.3f}", ep=epoch, skip=skipped)
                if step % t.log_every == 0 or step == 1 or not math.isfinite(gnorm):
                    logger.log("train", step, epoch=epoch, lr=t.lr * factor, grad_norm=gnorm, skipped=skipped,
                               samples_per_s=samples_seen / max(time.time() - t0, 1e-9), **accum_terms)
                accum_terms = {}
                if consecutive_bad >= t.max_nonfinite:
                    raise NonFiniteError(
                        f"stopping: {consecutive_bad} consecutive steps had a non-finite loss or gradient "
                        f"(step {step}); the last good checkpoint is {last_ckpt or 'none'}")
                if t.val_every and step % t.val_every == 0 and step < total_steps:
                    validate()
                want_stop = torch.tensor([float(stop.requested or (opts.stop_after_steps and invocation_steps >= opts.stop_after_steps))],
                                         device=info.device)
                all_reduce_sum(want_stop)
                if (t.ckpt_every and step % t.ckpt_every == 0) or want_stop.item() > 0:
                    save(epoch, batch_in_epoch)
                if want_stop.item() > 0:
                    status = "interrupted"
                    return done(status)
                if step >= total_steps:
                    break
            # epoch done (or max_steps reached mid-epoch)
            if batch_in_epoch >= batches_per_epoch:
                epoch += 1
                batch_in_epoch = 0
                if not t.val_every and step < total_steps:
                    validate()
                if not t.ckpt_every and step < total_steps:  # the final save follows
                    save(epoch, 0)
        validate()
        save(epoch, batch_in_epoch)
        return done(status)
    finally:
        stop.restore()
        if bar is not None:
            bar.close()
        logger.close()
        torch.use_deterministic_algorithms(prev_deterministic[0], warn_only=prev_deterministic[1])
        torch.set_num_threads(prev_threads)


def _result(status, step, epoch, skipped, t0, samples, ckpt, val, start_step) -> TrainResult:
    secs = time.time() - t0
    return TrainResult(status, step, epoch, skipped, secs, samples / max(secs, 1e-9), ckpt, dict(val), start_step)


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False
