"""Accuracy parity of bf16 inference: evaluate one checkpoint in fp32 and with ``eval.bf16=true`` (bf16
autocast + channels_last backbone) on the same samples, print both metric sets and the differences.

    python benchmarks/bf16_parity.py --checkpoint runs/demo/checkpoints/step_XXXXXXXX.pt --data runs/demo/data
    python benchmarks/bf16_parity.py --checkpoint CKPT --data DATA --max-samples 10 --json parity.json

The bar: the bf16 mIoU within 0.5 points of the fp32 one. Prints, never asserts (exit 0); writes both metric
sets, the differences and the seconds to benchmarks/results/bf16_parity.json (``--json PATH``: there instead),
which the next run overwrites.
"""

from __future__ import annotations

import argparse
import sys

from harness import clock, result_path, shown, write_result


def parity(checkpoint: str, data: str, split: str = "val", max_samples: int = 0, overrides=()) -> dict:
    """{"fp32": metrics, "bf16": metrics, "diff": {key: bf16 - fp32}, "seconds": {...}}."""
    import hybridocc  # noqa: F401  (compat shim)
    from hybridocc.engine.inference import evaluate_checkpoint

    out: dict = {"checkpoint": str(checkpoint), "split": split, "seconds": {}}
    for name, extra in (("fp32", ["eval.bf16=false"]), ("bf16", ["eval.bf16=true"])):
        t0 = clock()
        out[name] = evaluate_checkpoint(checkpoint, data, split, max_samples=max_samples,
                                        overrides=[*overrides, *extra], progress=False)
        out["seconds"][name] = clock() - t0
    out["diff"] = {k: out["bf16"][k] - v for k, v in out["fp32"].items()
                   if isinstance(v, (int, float)) and isinstance(out["bf16"].get(k), (int, float))
                   and k not in ("num_samples", "step")}
    return out


def _headline(metrics: dict) -> str:
    keys = [k for k in ("iou", "miou") if k in metrics]
    return ", ".join(f"{k} {100 * metrics[k]:.2f}" if metrics[k] <= 1 else f"{k} {metrics[k]:.2f}" for k in keys)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", choices=("train", "val"), default="val")
    ap.add_argument("--max-samples", type=int, default=0, help="first N samples (0 = all)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", default=str(result_path("bf16_parity")),
                    help="write the result here (default benchmarks/results/bf16_parity.json)")
    args = ap.parse_args(argv)
    res = parity(args.checkpoint, args.data, args.split, args.max_samples, args.overrides)
    n = res["fp32"].get("num_samples")
    for name in ("fp32", "bf16"):
        print(f"{name}: {_headline(res[name]) or res[name]}  ({n} samples, {res['seconds'][name]:.1f} s)")
    big = {k: v for k, v in res["diff"].items() if isinstance(v, float)}
    for key in [k for k in ("iou", "miou") if k in big]:
        scale = 100 if abs(res["fp32"][key]) <= 1 else 1
        print(f"bf16 - fp32 {key}: {scale * big[key]:+.2f} points")
    write_result(args.json, res)
    print(f"wrote {shown(args.json)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
