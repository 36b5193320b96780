"""``hybridocc <verb>``: argument parsing only; the work happens in synth/, engine/, viz/."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

VERBS = {
    "synth": "generate the embedded synthetic surround benchmark (real on-disk formats)",
    "train": "train a preset/config (torchrun for multi-GPU / multi-node)",
    "eval": "evaluate a checkpoint (SC IoU, SSC mIoU, per-class IoU; or Occ3D mIoU)",
    "predict": "write SurroundOcc-format .npy predictions (+ PNG) for an infos pkl",
    "viz": "render a prediction (and GT) as a BEV PNG or a self-contained HTML 3D viewer",
    "bench": "benchmarks that print ratios (HybridOcc vs SurroundOcc, ops)",
    "presets": "list the config presets",
}


def _write_json(path: str | None, payload: dict) -> None:
    if not path:
        return
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(payload, fh, indent=2, default=str)
    os.replace(tmp, p)


def _add_config_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--preset", help="preset name (hybridocc presets)")
    g.add_argument("--config", help="YAML config file (deltas over the defaults)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set train.lr=1e-4 (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hybridocc", description="HybridOcc multi-camera 3D occupancy, in plain PyTorch.",
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="verbs:\n" + "\n".join(f"  {k:<8} {v}" for k, v in VERBS.items())
                                     + "\n\nexit codes: 0 done, 1 error, 2 config error, 3 training interrupted "
                                       "(continue with --resume), 130 second Ctrl-C")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")

    p = sub.add_parser("synth", help=VERBS["synth"])
    p.add_argument("--out", required=True)
    p.add_argument("--num-train", type=int, default=240)
    p.add_argument("--num-val", type=int, default=60)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--grid", choices=("small", "nuscenes"), default="small")
    p.add_argument("--image-hw", type=int, nargs=2, default=(90, 160), metavar=("H", "W"))
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--json")

    p = sub.add_parser("train", help=VERBS["train"])
    _add_config_args(p)
    p.add_argument("--data", help="dataset root (overrides data.root)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--force", action="store_true", help="start over in a folder that holds another run")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json")

    p = sub.add_parser("eval", help=VERBS["eval"])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--split", choices=("train", "val"), default="val")
    p.add_argument("--max-samples", type=int, default=0)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json")

    p = sub.add_parser("predict", help=VERBS["predict"])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--info", required=True, help="infos pkl (legacy BEVFormer/SurroundOcc or mmdet3d v1)")
    p.add_argument("--data", default="", help="root for relative paths in the pkl (default: its folder rules)")
    p.add_argument("--out", required=True)
    p.add_argument("--no-png", action="store_true")
    p.add_argument("--json")

    p = sub.add_parser("viz", help=VERBS["viz"])
    p.add_argument("--pred", required=True, help="prediction .npy (SurroundOcc rows or dense)")
    p.add_argument("--gt", help="ground truth .npy")
    p.add_argument("--out", required=True, help="FILE.png or FILE.html")
    p.add_argument("--dataset", default="nuscenes")
    p.add_argument("--grid", choices=("small", "nuscenes", "occ3d", "semantickitti"), default=None,
                   help="grid of the volumes (default: the dataset's; 'small' = the synthetic demo grid)")
    p.add_argument("--json")

    p = sub.add_parser("bench", help=VERBS["bench"])
    p.add_argument("name", nargs="?", default="model", choices=("model", "ops"))
    p.add_argument("--json")
    p.add_argument("args", nargs=argparse.REMAINDER)

    sub.add_parser("presets", help=VERBS["presets"])
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.verb is None:
        parser.print_help()
        return 0
    from hybridocc.config import ConfigError

    try:
        return int(_dispatch(args) or 0)
    except ConfigError as exc:
        print(f"hybridocc {args.verb}: config error: {exc}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError, RuntimeError) as exc:
        print(f"hybridocc {args.verb}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"hybridocc {args.verb}: interrupted", file=sys.stderr)
        return 130


def _dispatch(args) -> int:
    if args.verb == "presets":
        from hybridocc.config import presets

        print(" ".join(presets()))
        return 0
    if args.verb == "synth":
        from hybridocc.geometry import grid_by_name
        from hybridocc.synth import generate_dataset

        summary = generate_dataset(args.out, args.num_train, args.num_val, args.seed, grid_by_name(args.grid),
                                   image_hw=tuple(args.image_hw), workers=args.workers)
        payload = summary.to_dict() if hasattr(summary, "to_dict") else vars(summary)
        print(f"synth: {args.num_train}+{args.num_val} scenes -> {args.out} "
              f"({payload.get('scenes_per_second', 0):.2f} scenes/s)")
        _write_json(args.json, payload)
        return 0
    if args.verb == "train":
        from hybridocc.config import load_config

        if not args.preset and not args.config:
            raise ValueError("train needs --preset NAME or --config FILE")
        cfg = load_config(args.preset, args.config, args.overrides)  # config errors surface before heavy imports
        from hybridocc.engine.distributed import cleanup, init_distributed
        from hybridocc.engine.trainer import TrainOptions, train

        info = init_distributed()
        try:
            res = train(cfg, args.out, args.data, TrainOptions(resume=args.resume, force=args.force,
                                                                progress=not args.no_progress), info)
        finally:
            cleanup()
        if info.is_main:
            m = res.val_metrics
            print(f"train: {res.status} at step {res.step} (epoch {res.epoch}), {res.samples_per_second:.2f} samples/s, "
                  f"skipped {res.skipped_steps}; val iou={m.get('iou', float('nan')):.4f} "
                  f"miou={m.get('miou', float('nan')):.4f}; checkpoint {res.last_checkpoint}")
            _write_json(args.json, vars(res))
        return 0 if res.status == "finished" else 3
    if args.verb == "eval":
        from hybridocc.engine.distributed import cleanup, init_distributed
        from hybridocc.engine.inference import evaluate_checkpoint

        info = init_distributed()
        try:
            result = evaluate_checkpoint(args.checkpoint, args.data, args.split, info, args.max_samples,
                                         args.overrides, progress=not args.no_progress)
        finally:
            cleanup()
        if info.is_main:
            if "iou" in result and result.get("metric") != "occ3d":
                print(f"eval: {result['num_samples']} samples, SC IoU {result['iou']:.4f}, SSC mIoU {result['miou']:.4f}")
            else:
                print(f"eval: {result['num_samples']} samples, Occ3D mIoU {result['miou']:.4f}")
            _write_json(args.json, result)
        return 0
    if args.verb == "predict":
        from hybridocc.engine.inference import predict_infos

        result = predict_infos(args.checkpoint, args.info, args.out, args.data or None, png=not args.no_png)
        print(f"predict: wrote {result['num_samples']} predictions to {args.out}")
        _write_json(args.json, result)
        return 0
    if args.verb == "viz":
        from hybridocc.geometry import NAMED_GRIDS, OCC3D_GRID, SEMANTICKITTI_GRID
        from hybridocc.viz import viz_main

        grids = {**NAMED_GRIDS, "occ3d": OCC3D_GRID, "semantickitti": SEMANTICKITTI_GRID}
        out = viz_main(args.pred, args.gt, args.out, dataset=args.dataset,
                       grid=grids[args.grid] if args.grid else None)
        print(f"viz: wrote {out or args.out}")
        _write_json(args.json, {"out": str(out or args.out)})
        return 0
    if args.verb == "bench":
        import runpy

        script = Path(__file__).resolve().parents[1] / "benchmarks" / ("bench_model.py" if args.name == "model" else "bench_ops.py")
        if not script.is_file():
            raise FileNotFoundError(f"{script}: benchmark scripts live in the source checkout's benchmarks/")
        sys.argv = [str(script), *args.args]
        runpy.run_path(str(script), run_name="__main__")
        return 0
    raise ValueError(f"unknown verb {args.verb}")


if __name__ == "__main__":
    sys.exit(main())
