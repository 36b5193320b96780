"""Measure training throughput and peak RSS of one config (not a test; run it by hand).

    python -m tests.engine.measure_train --data DIR [--preset synthetic] [--tiny] [--steps 10] [--set k=v ...]

Trains ``--steps`` optimizer steps into a temporary run folder in THIS process and prints one JSON line:
steady-state samples/s (steps 2..N from the log's wall-clock times, so start-up and the first step's warm-up
are left out), the TrainResult's overall samples/s (includes the final validation + checkpoint), peak RSS
(resource.getrusage of this process, and of its DataLoader workers), and the time to import + build.
``--tiny`` applies the engine tests' tiny config (tests/helpers/engine_data.py). Run it from the repository
root (``tests`` is imported from there).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

T0 = time.time()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--preset", default="synthetic")
    ap.add_argument("--tiny", action="store_true")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()

    from hybridocc.config import load_config
    from hybridocc.engine.logging import read_log
    from hybridocc.engine.trainer import TrainOptions, train

    overrides = []
    if args.tiny:
        from tests.helpers.engine_data import engine_overrides

        overrides = engine_overrides()
    overrides += [f"train.max_steps={args.steps}", "train.ckpt_every=0", "eval.max_samples=1", *args.overrides]
    cfg = load_config(args.preset, overrides=overrides)
    with tempfile.TemporaryDirectory() as tmp:
        res = train(cfg, Path(tmp) / "run", args.data, TrainOptions(progress=False))
        recs = [r for r in read_log(Path(tmp) / "run" / "log.jsonl") if r["kind"] == "train"]
    t = {r["step"]: r["time"] for r in recs}
    per_step = cfg.train.batch_size * cfg.train.accumulate
    steady = per_step * (args.steps - 1) / max(t[args.steps] - t[1], 1e-9) if args.steps > 1 else float("nan")
    first = recs[0]
    print(json.dumps({
        "preset": args.preset, "tiny": args.tiny, "steps": res.step, "batch_size": cfg.train.batch_size,
        "threads": cfg.train.threads, "num_workers": cfg.data.num_workers, "nerf": cfg.model.nerf.enabled,
        "backbone": cfg.model.backbone.name, "grid": list(cfg.data.grid.shape), "cameras": len(cfg.data.cameras),
        "steady_samples_per_s": round(steady, 3), "overall_samples_per_s": round(res.samples_per_second, 3),
        "seconds_per_step": round((t[args.steps] - t[1]) / max(args.steps - 1, 1), 3),
        "startup_s": round(first["time"] - T0, 2),
        "max_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "max_rss_children_mb": round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1),
        "final_loss": recs[-1].get("total"),
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
