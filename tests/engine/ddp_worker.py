"""torchrun worker of the DDP test: train with the engine, then evaluate the result sharded over the ranks.

Usage, from the repository root (``tests`` is imported from there):
    python -m torch.distributed.run --standalone --nproc_per_node 2 -m tests.engine.ddp_worker DATA RUN OUT.json
        [--inject STEP,STEP] [--empty-rank R] [--no-eval] [OVERRIDE ...]
Rank 0 writes OUT.json: the TrainResult, the sharded evaluation of the final weights (every val sample),
each rank's evaluated sample count and peak RSS, the ``find_unused_parameters`` its DDP got and the query
counts of its training forwards. ``--empty-rank R``: on rank R every other training forward (the first
included) runs with θ = 1, so that its sparse levels get no query (the other ranks' do). ``--no-eval``:
no sharded evaluation after training.
"""

from __future__ import annotations

import json
import resource
import sys
from pathlib import Path

import torch.distributed as dist

from tests.helpers.engine_data import engine_config

from hybridocc.data.datasets import build_dataset
from hybridocc.engine.distributed import cleanup, init_distributed
from hybridocc.engine.evaluate import evaluate_model
from hybridocc.engine.inference import load_model
from hybridocc.engine.trainer import TrainOptions, train


def main(argv: list[str]) -> int:
    data, run, out, rest = argv[0], argv[1], argv[2], argv[3:]
    inject: set[int] = set()
    empty_rank, run_eval = None, True
    while rest[:1] and rest[0].startswith("--"):
        if rest[0] == "--inject":
            inject = {int(v) for v in rest[1].split(",") if v}
            rest = rest[2:]
        elif rest[0] == "--empty-rank":
            empty_rank, rest = int(rest[1]), rest[2:]
        elif rest[0] == "--no-eval":
            run_eval, rest = False, rest[1:]
        else:
            raise SystemExit(f"ddp_worker: unknown option {rest[0]}")
    cfg = engine_config(*rest)
    info = init_distributed("cpu")
    find_unused: list[bool] = []
    sizes: list[list[int]] = []
    _record_ddp(find_unused)
    _record_queries(sizes, empty=empty_rank == info.rank)
    try:
        res = train(cfg, run, data, TrainOptions(progress=False, inject_nonfinite=inject), info)
        seen: list[str] = []
        metrics = None
        if run_eval:
            model, cfg2, _ = load_model(res.last_checkpoint)
            metrics = evaluate_model(model, build_dataset(cfg2, "val", data), cfg2, info, progress=False, max_samples=0,
                                     on_batch=lambda batch, output: seen.extend(m.token for m in batch.meta))
        per_rank = [None] * info.world_size
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        dist.all_gather_object(per_rank, {"tokens": seen, "max_rss_kb": rss, "find_unused_parameters": find_unused,
                                          "train_queries": sizes})
    finally:
        cleanup()
    if info.is_main:
        Path(out).write_text(json.dumps({"train": vars(res), "eval": metrics, "world_size": info.world_size,
                                         "ranks": per_rank}, default=str))
    return 0


def _record_ddp(flags: list[bool]) -> None:
    """Every DistributedDataParallel built in this process appends its ``find_unused_parameters`` to flags."""
    import torch

    base = torch.nn.parallel.DistributedDataParallel

    class Recording(base):
        def __init__(self, *args, **kwargs):
            flags.append(bool(kwargs.get("find_unused_parameters", False)))
            super().__init__(*args, **kwargs)

    torch.nn.parallel.DistributedDataParallel = Recording


def _record_queries(sizes: list[list[int]], empty: bool) -> None:
    """The trainer's model appends the query count of each level to sizes at every training forward (the
    start-up probe's included); with ``empty`` every other one, the first included, runs with θ = 1."""
    import hybridocc.engine.trainer as trainer_mod

    build = trainer_mod.build_model

    def build_recording(cfg):
        model = build(cfg)
        forward, theta = model.forward, model.threshold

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
    sys.exit(main(sys.argv[1:]))
