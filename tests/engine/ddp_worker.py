"""torchrun worker of the DDP tests: train with the engine, then evaluate the result sharded over the ranks;
several such jobs in turn in the same processes and process group (one start-up for all of them).

Usage, from the repository root (``tests`` is imported from there):
    python -m torch.distributed.run --standalone --nproc_per_node 2 -m tests.engine.ddp_worker DATA JOB
        [--then JOB ...]
    JOB = RUN OUT.json [--inject STEP,STEP] [--empty-rank R] [--no-eval] [OVERRIDE ...]
For each job, in the order given, rank 0 first prints the line ``ddp_worker: job <RUN's folder name>`` to
stdout and to stderr (what the job prints follows it), and in the end writes OUT.json: the TrainResult, the
sharded evaluation of the final weights (every val sample), each rank's evaluated sample count and peak RSS,
the ``find_unused_parameters`` its DDP got and the query counts of its training forwards. ``--empty-rank R``:
on rank R every other training forward of the job (the first included) runs with θ = 1, so that its sparse
levels get no query (the other ranks' do). ``--no-eval``: no sharded evaluation after training.

The process ends with ``os._exit`` once the process group is destroyed: DDP keeps the gloo backend, and with
it its worker threads, alive past ``destroy_process_group``, and a worker thread still releasing the tensors
of the last collective when the interpreter finalises needs the GIL, which Python 3.11 answers by ending the
thread mid-unwind: std::terminate ("terminate called without an active exception"), SIGABRT, on a rank whose
run had succeeded.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import traceback
from pathlib import Path

import torch.distributed as dist

from tests.helpers.engine_data import engine_config

from hybridocc.data.datasets import build_dataset
from hybridocc.engine.distributed import cleanup, init_distributed
from hybridocc.engine.evaluate import evaluate_model
from hybridocc.engine.inference import load_model
from hybridocc.engine.trainer import TrainOptions, train

JOB_MARKER = "ddp_worker: job "


def parse_jobs(args: list[str]) -> list[dict]:
    """``JOB [--then JOB ...]`` -> one dict per job (run, out, inject, empty_rank, run_eval, overrides)."""
    jobs, segment = [], []
    for arg in [*args, "--then"]:
        if arg != "--then":
            segment.append(arg)
            continue
        if len(segment) < 2:
            raise SystemExit(f"ddp_worker: a job needs RUN and OUT.json, got {segment}")
        job = {"run": segment[0], "out": segment[1], "inject": set(), "empty_rank": None, "run_eval": True}
        rest = segment[2:]
        while rest[:1] and rest[0].startswith("--"):
            if rest[0] == "--inject":
                job["inject"] = {int(v) for v in rest[1].split(",") if v}
                rest = rest[2:]
            elif rest[0] == "--empty-rank":
                job["empty_rank"], rest = int(rest[1]), rest[2:]
            elif rest[0] == "--no-eval":
                job["run_eval"], rest = False, rest[1:]
            else:
                raise SystemExit(f"ddp_worker: unknown option {rest[0]}")
        job["overrides"] = rest
        jobs.append(job)
        segment = []
    return jobs


def main(argv: list[str]) -> int:
    data, jobs = argv[0], parse_jobs(argv[1:])
    info = init_distributed("cpu")
    record = {"find_unused": [], "sizes": [], "empty": False}
    _record_ddp(record)
    _record_queries(record)
    try:
        for job in jobs:
            if info.is_main:
                for stream in (sys.stdout, sys.stderr):
                    print(JOB_MARKER + Path(job["run"]).name, file=stream, flush=True)
            _run_job(job, data, info, record)
    finally:
        cleanup()
    return 0


def _run_job(job: dict, data: str, info, record: dict) -> None:
    record["find_unused"].clear()
    record["sizes"].clear()
    record["empty"] = job["empty_rank"] == info.rank
    cfg = engine_config(*job["overrides"])
    res = train(cfg, job["run"], data, TrainOptions(progress=False, inject_nonfinite=job["inject"]), info)
    seen: list[str] = []
    metrics = None
    if job["run_eval"]:
        model, cfg2, _ = load_model(res.last_checkpoint)
        metrics = evaluate_model(model, build_dataset(cfg2, "val", data), cfg2, info, progress=False, max_samples=0,
                                 on_batch=lambda batch, output: seen.extend(m.token for m in batch.meta))
    per_rank = [None] * info.world_size
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    dist.all_gather_object(per_rank, {"tokens": seen, "max_rss_kb": rss,
                                      "find_unused_parameters": list(record["find_unused"]),
                                      "train_queries": list(record["sizes"])})
    if info.is_main:
        Path(job["out"]).write_text(json.dumps({"train": vars(res), "eval": metrics, "world_size": info.world_size,
                                                "ranks": per_rank}, default=str))


def _record_ddp(record: dict) -> None:
    """Every DistributedDataParallel built in this process appends its ``find_unused_parameters`` to
    ``record["find_unused"]``."""
    import torch

    base = torch.nn.parallel.DistributedDataParallel

    class Recording(base):
        def __init__(self, *args, **kwargs):
            record["find_unused"].append(bool(kwargs.get("find_unused_parameters", False)))
            super().__init__(*args, **kwargs)

    torch.nn.parallel.DistributedDataParallel = Recording


def _record_queries(record: dict) -> None:
    """The trainer's model appends the query count of each level to ``record["sizes"]`` at every training
    forward (the start-up probe's included); with ``record["empty"]`` set when the model is built, every other
    one, the first included, runs with θ = 1."""
    import hybridocc.engine.trainer as trainer_mod

    build = trainer_mod.build_model
    sizes = record["sizes"]

    def build_recording(cfg):
        model = build(cfg)
        forward, theta, empty = model.forward, model.threshold, record["empty"]

        def recording_forward(batch, *args, **kwargs):
            if not model.training:
                return forward(batch, *args, **kwargs)
            model.threshold = 1.0 if empty and len(sizes) % 2 == 0 else theta
            try:
                out = forward(batch, *args, **kwargs)
            finally:
                model.threshold = theta
            sizes.append([-1 if lv.prediction is None else lv.queries.size for lv in out.levels])
            return out

        model.forward = recording_forward
        return model

    trainer_mod.build_model = build_recording


if __name__ == "__main__":
    try:
        code = main(sys.argv[1:])
    except BaseException:  # noqa: BLE001 (printed, then the exit code says it)
        traceback.print_exc()
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
