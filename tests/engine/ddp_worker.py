"""torchrun worker of the DDP test: train with the engine, then evaluate the result sharded over the ranks.

Usage, from the repository root (``tests`` is imported from there):
    python -m torch.distributed.run --standalone --nproc_per_node 2 -m tests.engine.ddp_worker DATA RUN OUT.json
        [--inject STEP,STEP] [OVERRIDE ...]
Rank 0 writes OUT.json: the TrainResult, the sharded evaluation of the final weights (every val sample),
and each rank's evaluated sample count and peak RSS.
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
    if rest[:1] == ["--inject"]:
        inject = {int(v) for v in rest[1].split(",") if v}
        rest = rest[2:]
    cfg = engine_config(*rest)
    info = init_distributed("cpu")
    try:
        res = train(cfg, run, data, TrainOptions(progress=False, inject_nonfinite=inject), info)
        model, cfg2, _ = load_model(res.last_checkpoint)
        seen: list[str] = []
        metrics = evaluate_model(model, build_dataset(cfg2, "val", data), cfg2, info, progress=False, max_samples=0,
                                 on_batch=lambda batch, output: seen.extend(m.token for m in batch.meta))
        per_rank = [None] * info.world_size
        dist.all_gather_object(per_rank, {"tokens": seen, "max_rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss})
    finally:
        cleanup()
    if info.is_main:
        Path(out).write_text(json.dumps({"train": vars(res), "eval": metrics, "world_size": info.world_size,
                                         "ranks": per_rank}, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
