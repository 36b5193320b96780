"""``hybridocc <verb>``: argument parsing only; the work happens in synth/, engine/, viz/."""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path

VERBS = {
    "synth": "generate the embedded synthetic surround benchmark (real on-disk formats)",
    "train": "train a preset/config (torchrun for multi-GPU / multi-node)",
    "eval": "evaluate a checkpoint (SC IoU, SSC mIoU, per-class IoU; or Occ3D mIoU)",
    "predict": "write predictions in the dataset's format (+ PNG) for an infos pkl or your own cameras (JSON)",
    "viz": "render a prediction (and GT) as a BEV PNG or a self-contained HTML 3D viewer",
    "bench": "benchmarks that print ratios (HybridOcc vs SurroundOcc, ops)",
    "presets": "list the config presets",
    "check-data": "check a dataset's files (images vs K, calibration, LiDAR layout, GT grid) before training",
    "ablate": "re-run the paper's ablation tables IV-VI and the decide table on the synthetic benchmark "
              "(resumable; make tables)",
}


FORMAT_NAMES = {".npy": "SurroundOcc rows .npy", ".npz": "Occ3D semantics .npz, 17 = free",
                ".label": "SemanticKITTI .label raw ids"}
"""How the predict summary line names each prediction format."""


def _write_json(path: str | None, payload: dict) -> None:
    """Strict JSON (null for NaN / inf), written atomically."""
    if not path:
        return
    from hybridocc.fileio import write_json

    write_json(path, payload)


def _nonneg_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0 (0 = all), got {value}")
    return value


# ------------------------------------------------------------------------------------ output checks
def _first_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_writable(path: Path, flag: str, want_dir: bool) -> None:
    """Refuse (one line) an output path that cannot be written, before any work: a file where a folder is
    wanted (or the reverse), a parent that is a file, a read-only folder. A special file (``/dev/stdout``,
    a FIFO) is checked for writing itself; a symbolic link for the file it points to."""
    from hybridocc.fileio import is_special, resolve_link

    if not want_dir and is_special(path):
        if not os.access(path, os.W_OK):
            raise ValueError(f"{flag} {path}: is not writable (no permission)")
        return
    path = resolve_link(path)
    if path.exists():
        if want_dir and not path.is_dir():
            raise ValueError(f"{flag} {path}: exists and is not a folder")
        if not want_dir and path.is_dir():
            raise ValueError(f"{flag} {path}: is a folder; give a file name")
    base = _first_existing(path if want_dir else path.parent)
    if not base.is_dir():
        raise ValueError(f"{flag} {path}: {base} is a file, not a folder")
    if not os.access(base, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: {base} is not writable (read-only file system or no permission)")


def _check_outputs(args) -> None:
    json_path = getattr(args, "json", None)
    if json_path:
        _check_writable(Path(json_path), "--json", want_dir=False)
    out = getattr(args, "out", None)
    if out and args.verb in ("synth", "train", "predict", "ablate"):
        _check_writable(Path(out), "--out", want_dir=True)
    elif out and args.verb == "viz":
        _check_writable(Path(out), "--out", want_dir=False)


# ------------------------------------------------------------------------------------ error messages
_EXC_LINE = re.compile(r"^[A-Za-z_][\w.]*: (.+)$")


def _worker_error(text: str) -> str | None:
    """A DataLoader worker's re-raised exception ("Caught X in DataLoader worker process N. Original
    Traceback ...") -> the original message: the traceback's last line without its ``module.Type: ``."""
    if not text.startswith("Caught ") or "Original Traceback" not in text:
        return None
    last = [ln for ln in text.strip().splitlines() if ln.strip()][-1].strip()
    match = _EXC_LINE.match(last)
    return match.group(1).strip() if match else last


MAX_ERROR_LINE = 1000
"""Longest error line printed (a message quoting user data is cut there)."""


def _cut(line: str) -> str:
    return line if len(line) <= MAX_ERROR_LINE else line[: MAX_ERROR_LINE - 3] + "..."


def error_line(exc: BaseException) -> str:
    """One line for ``exc`` (at most :data:`MAX_ERROR_LINE` characters; a report: one such line per
    problem)."""
    return "\n".join(_cut(line) for line in _error_text(exc).splitlines()) or type(exc).__name__


def _error_text(exc: BaseException) -> str:
    """The message of our errors, the file and reason of an OSError, the original message of an exception
    re-raised from a DataLoader worker, else "Type: first line"."""
    text = str(exc)
    if getattr(exc, "multiline", False):  # a report: one line per problem
        return text
    unwrapped = _worker_error(text)
    if unwrapped is not None:
        return unwrapped
    if isinstance(exc, OSError) and exc.filename and exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
    if isinstance(exc, KeyError):
        text = f"missing key {text}"
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not lines:
        return type(exc).__name__
    if isinstance(exc, (ValueError, RuntimeError, OSError)):
        return lines[0]
    return f"{type(exc).__name__}: {lines[0]}"


def _add_config_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--preset", help="preset name (hybridocc presets)")
    g.add_argument("--config", help="YAML config file (deltas over the defaults)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set train.lr=1e-4 (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hybridocc", description="HybridOcc multi-camera 3D occupancy, in plain PyTorch.",
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="verbs:\n" + "\n".join(f"  {k:<10} {v}" for k, v in VERBS.items())
                                     + "\n\nexit codes: 0 done, 1 error, 2 config error, 3 interrupted "
                                       "(train: continue with --resume), 130 second Ctrl-C"
                                       "\nHYBRIDOCC_TRACEBACK=1 shows the traceback of an error")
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
    p.add_argument("--max-samples", type=_nonneg_int, default=0, help="evaluate the first N samples (0 = all)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json")

    p = sub.add_parser("predict", help=VERBS["predict"])
    p.add_argument("--checkpoint", required=True)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--info", help="infos pkl (legacy BEVFormer/SurroundOcc or mmdet3d v1; Occ3D: also its "
                                    "annotations.json; SemanticKITTI: a sequence folder or a folder of them)")
    src.add_argument("--cameras", help='camera JSON: {"cameras": [{"name", "image", "intrinsics" 3x3, '
                                       '"cam2grid" 4x4}, ...]} (image paths relative to the JSON\'s folder)')
    p.add_argument("--data", default="", help="root for relative paths in the pkl (default: its folder rules)")
    p.add_argument("--out", required=True)
    p.add_argument("--no-png", action="store_true")
    p.add_argument("--no-html", action="store_true", help="--cameras: no 3-D viewer page")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override on the checkpoint's config, e.g. eval.bf16=true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json")

    p = sub.add_parser("viz", help=VERBS["viz"])
    p.add_argument("--pred", required=True, help="prediction: .npy (SurroundOcc rows or dense), Occ3D .npz "
                                                 "(semantics; --dataset occ3d) or SemanticKITTI .label")
    p.add_argument("--gt", help="ground truth, the same formats")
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

    p = sub.add_parser("check-data", help=VERBS["check-data"])
    _add_config_args(p)
    p.add_argument("--data", help="dataset root (overrides data.root)")
    p.add_argument("--split", choices=("train", "val"), default="train")
    p.add_argument("--max-samples", type=int, default=0, help="check only the first N samples (0 = all)")
    p.add_argument("--quick", action="store_true", help="image headers only, no LiDAR projection statistics")
    p.add_argument("--no-gt", action="store_true", help="skip the ground truth (inference-only data)")
    p.add_argument("--json")

    p = sub.add_parser("ablate", help=VERBS["ablate"])
    p.add_argument("--table", required=True, choices=("iv", "v", "vi", "decide", "quick", "all"),
                   help="paper table IV / V / VI, decide (oracle proposals, encoder gradient x training proposals), "
                        "quick (full, no-nerf, surroundocc; 3 seeds) or all (iv, v, vi, decide)")
    p.add_argument("--out", default="runs/tables", help="results.json, tables.md, table_*.png, runs/, data/")
    p.add_argument("--steps", type=int, default=None, help="optimizer steps per run (default: the make-tables budget)")
    p.add_argument("--seeds", type=int, default=None,
                   help="paired seeds 0..N-1 for every row (default 3, full and no-nerf 5; quick 3)")
    p.add_argument("--num-train", type=int, default=None, help="training scenes of the benchmark")
    p.add_argument("--num-val", type=int, default=None, help="val scenes of the benchmark")
    p.add_argument("--bench-json", default=None,
                   help="benchmarks/bench_model.py --json output for Table VI (default <out>/bench_model.json)")
    p.add_argument("--rows", default="", help="comma-separated subset of the table's rows (default: all)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="extra override for every row (part of each run's identity)")
    return parser


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    """``warnings`` output of the CLI: "warning: MESSAGE" on one line (no source file, no code line)."""
    text = " ".join(str(message).split())
    return f"warning: {text}\n"


_INPUT_FLAGS = ("checkpoint", "info", "pred", "gt", "config", "bench_json")
"""Arguments naming an input file: a FIFO or device there is refused (reading it would wait forever)."""


def _check_inputs(args) -> None:
    """Refuse (one line) an input path that exists but is a FIFO, socket or device, before any work."""
    import stat

    for name in _INPUT_FLAGS:
        value = getattr(args, name, None)
        if not value:
            continue
        try:
            mode = os.stat(value).st_mode
        except OSError:
            continue  # missing: the reader names it
        if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
            kind = "a FIFO" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else "a device"
            raise ValueError(f"--{name.replace('_', '-')} {value}: is {kind}, not a regular file")


def main(argv: list[str] | None = None) -> int:
    import warnings

    from hybridocc.engine.signals import received_count, record_interrupts

    record_interrupts()
    signals_before = received_count()
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.verb is None:
        parser.print_help()
        return 0
    from contextlib import nullcontext

    from hybridocc.config import ConfigError
    from hybridocc.engine.signals import Interrupted, interrupt_on_signals, received_since

    previous_format = warnings.formatwarning
    warnings.formatwarning = _one_line_warning
    try:
        _check_inputs(args)
        _check_outputs(args)
        # eval / predict stop at once on SIGTERM / SIGINT (start-up included), removing any temp file
        with interrupt_on_signals() if args.verb in ("eval", "predict") else nullcontext():
            return int(_dispatch(args) or 0)
    except ConfigError as exc:
        print(f"hybridocc {args.verb}: config error: {exc}", file=sys.stderr)
        return 2
    except Interrupted as exc:
        _close_progress_bars()
        print(f"hybridocc {args.verb}: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        _close_progress_bars()
        print(f"hybridocc {args.verb}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # every other failure: one line (HYBRIDOCC_TRACEBACK=1 shows the traceback)
        if os.environ.get("HYBRIDOCC_TRACEBACK"):
            raise
        _close_progress_bars()
        signum = received_since(signals_before)
        if signum is not None:  # an error that follows a Ctrl-C / SIGTERM (a half-done import): the interruption
            import signal

            print(f"hybridocc {args.verb}: interrupted by {signal.Signals(signum).name}", file=sys.stderr)
            return 3 if args.verb in ("eval", "predict", "train") else 130
        print(f"hybridocc {args.verb}: error: {error_line(exc)}", file=sys.stderr)
        return 1
    finally:
        warnings.formatwarning = previous_format


def _close_progress_bars() -> None:
    """Close every tqdm bar still open, so that the one-line message that follows starts its own line. A bar
    whose code closes it in a ``finally`` is closed already; this catches one that an interruption left open
    (a signal inside tqdm's constructor, or between it and the ``try`` that would close it)."""
    module = sys.modules.get("tqdm")
    if module is None:  # no bar was ever made
        return
    for bar in list(getattr(module.tqdm, "_instances", ())):
        bar.close()


def _presets(args) -> int:
    from hybridocc.config import presets

    print(" ".join(presets()))
    return 0


def _synth(args) -> int:
    from hybridocc.geometry import grid_by_name
    from hybridocc.synth import generate_dataset

    summary = generate_dataset(args.out, args.num_train, args.num_val, args.seed, grid_by_name(args.grid),
                               image_hw=tuple(args.image_hw), workers=args.workers)
    payload = summary.to_dict() if hasattr(summary, "to_dict") else vars(summary)
    print(f"synth: {args.num_train}+{args.num_val} scenes -> {args.out} "
          f"({payload.get('scenes_per_second', 0):.2f} scenes/s)")
    _write_json(args.json, payload)
    return 0


def _train(args) -> int:
    from hybridocc.config import load_config

    if not args.preset and not args.config:
        raise ValueError("train needs --preset NAME or --config FILE")
    from hybridocc.engine.signals import interrupt_on_signals

    with interrupt_on_signals():  # start-up: a stop signal is one line (the trainer guards its own start)
        cfg = load_config(args.preset, args.config, args.overrides)  # config errors before heavy imports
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


def _eval(args) -> int:
    from hybridocc.engine.distributed import cleanup, init_distributed
    from hybridocc.engine.inference import evaluate_checkpoint

    info = init_distributed()
    try:
        result = evaluate_checkpoint(args.checkpoint, args.data, args.split, info, args.max_samples,
                                     args.overrides, progress=not args.no_progress)
    finally:
        cleanup()
    if info.is_main:
        _print_eval(result)
        _write_json(args.json, result)
    return 0


def _print_eval(result: dict) -> None:
    """The lines ``hybridocc eval`` prints for an evaluation result."""
    if "iou" in result and result.get("metric") != "occ3d":
        print(f"eval: {result['num_samples']} samples, SC IoU {result['iou']:.4f}, SSC mIoU {result['miou']:.4f}")
    else:
        print(f"eval: {result['num_samples']} samples, Occ3D mIoU {result['miou']:.4f}")
    if result.get("occupancy_threshold") is not None:
        print(f"labels: occupied where 1 - p_empty >= {result['occupancy_threshold']:g} "
              "(eval.occupancy_threshold), else empty")

    def _f(x):  # strict JSON holds null for an undefined value
        return "n/a" if x is None else f"{x:.4f}"

    if result.get("visible") and result.get("occluded"):  # a camera-visibility mask (synthetic data)
        v, o = result["visible"], result["occluded"]
        print(f"visibility: visible SC IoU {_f(v['iou'])} / mIoU {_f(v['miou'])}, "
              f"occluded SC IoU {_f(o['iou'])} / mIoU {_f(o['miou'])}")
    if result.get("range"):
        print("range: " + ", ".join(f"{k} m SC IoU {_f(b['iou'])} / mIoU {_f(b['miou'])}"
                                    for k, b in result["range"].items()))
    if result.get("rayiou"):
        r = result["rayiou"]
        print(f"rayiou: RayIoU {_f(r['rayiou'])} (@1 {_f(r['rayiou@1'])}, @2 {_f(r['rayiou@2'])}, "
              f"@4 {_f(r['rayiou@4'])}) over {r['num_rays']} rays; origins: {r['origins']}")
    if result.get("above_ground") or result.get("non_ground"):
        a, g = result.get("above_ground") or {}, result.get("non_ground") or {}
        print(f"geometry: above-ground SC IoU {_f(a.get('iou'))} ({a.get('pred', 0)} predicted / "
              f"{a.get('gt', 0)} GT voxels in z-layers >= 1), non-ground SC IoU {_f(g.get('iou'))}")
    if result.get("by_height"):
        print("by height: " + ", ".join(f"z{r['z']} {_f(r['iou'])}" for r in result["by_height"]))
    if result.get("proposals"):
        from hybridocc.metrics.proposals import format_proposals

        print(format_proposals(result["proposals"]))
    if result.get("nerf_proposals"):
        from hybridocc.metrics.proposals import format_nerf_proposals

        print(format_nerf_proposals(result["nerf_proposals"]))
    for r in result.get("depth") or ():
        print(f"rendered depth V{r['level']}: AbsRel {_f(r['abs_rel'])}, RMSE {_f(r['rmse'])} m, "
              f"delta1 {_f(r['delta1'])} over {r['rays']} LiDAR rays inside the grid")
    if result.get("depth_cue"):
        c = result["depth_cue"]
        print(f"depth cue (mean of its distribution): AbsRel {_f(c['abs_rel'])}, RMSE {_f(c['rmse'])} m, "
              f"delta1 {_f(c['delta1'])} over {c['cells']} map cells with a LiDAR point")


def _predict(args) -> int:
    from hybridocc.engine.inference import predict_cameras, predict_infos

    if args.cameras:
        if args.data:
            raise ValueError("--data: image paths of --cameras resolve against the JSON's folder; drop --data")
        result = predict_cameras(args.checkpoint, args.cameras, args.out, png=not args.no_png,
                                 html=not args.no_html, progress=not args.no_progress, overrides=args.overrides)
        n = len(result["cameras"])
        print(f"predict: wrote {result['num_samples']} prediction{'s' * (result['num_samples'] != 1)} "
              f"({n} camera{'s' * (n != 1)}: {', '.join(result['cameras'])}) to {args.out} "
              f"({FORMAT_NAMES[result['format']]})")
    else:
        result = predict_infos(args.checkpoint, args.info, args.out, args.data or None, png=not args.no_png,
                               progress=not args.no_progress, overrides=args.overrides)
        print(f"predict: wrote {result['num_samples']} predictions to {args.out} ({FORMAT_NAMES[result['format']]})")
    _write_json(args.json, result)
    return 0


def _viz(args) -> int:
    from hybridocc.geometry import NAMED_GRIDS, OCC3D_GRID, SEMANTICKITTI_GRID
    from hybridocc.viz import viz_main

    grids = {**NAMED_GRIDS, "occ3d": OCC3D_GRID, "semantickitti": SEMANTICKITTI_GRID}
    out = viz_main(args.pred, args.gt, args.out, dataset=args.dataset,
                   grid=grids[args.grid] if args.grid else None)
    print(f"viz: wrote {out or args.out}")
    _write_json(args.json, {"out": str(out or args.out)})
    return 0


def _check_data(args) -> int:
    from hybridocc.config import load_config
    from hybridocc.data.check import check_dataset

    if not args.preset and not args.config:
        raise ValueError("check-data needs --preset NAME or --config FILE")
    if args.max_samples < 0:
        raise ValueError(f"--max-samples: expected >= 0, got {args.max_samples}")
    cfg = load_config(args.preset, args.config, args.overrides)
    report = check_dataset(cfg, args.data, args.split, args.max_samples, quick=args.quick, load_gt=not args.no_gt)
    print(report.format())
    _write_json(args.json, report.to_dict())
    return 0 if report.ok else 1


def _ablate(args) -> int:
    from hybridocc.engine import ablate

    kw = {k: v for k, v in (("num_train", args.num_train), ("num_val", args.num_val)) if v is not None}
    ablate.main(args.table, args.out, args.steps, args.seeds, extra=args.overrides, bench_json=args.bench_json,
                only=tuple(r for r in args.rows.split(",") if r), **kw)
    return 0


def _bench(args) -> int:
    import runpy

    name = "bench_model.py" if args.name == "model" else "bench_ops.py"
    script = Path(__file__).resolve().parents[1] / "benchmarks" / name
    if not script.is_file():
        raise FileNotFoundError(f"{script}: benchmark scripts live in the source checkout's benchmarks/")
    if args.json and args.name != "model":
        raise ValueError("bench ops prints its ratios only (no --json)")
    sys.argv = [str(script), *args.args, *(["--json", args.json] if args.json else [])]
    # as `python SCRIPT` has it: the script's folder first on sys.path (it imports its sibling benchmarks/harness.py)
    sys.path.insert(0, str(script.parent))
    try:
        runpy.run_path(str(script), run_name="__main__")
    finally:
        sys.path.remove(str(script.parent))
    return 0


HANDLERS = {
    "presets": _presets, "synth": _synth, "train": _train, "eval": _eval, "predict": _predict, "viz": _viz,
    "check-data": _check_data, "ablate": _ablate, "bench": _bench,
}
"""Verb -> the function that runs it (``args`` -> exit code)."""


def _dispatch(args) -> int:
    handler = HANDLERS.get(args.verb)
    if handler is None:
        raise ValueError(f"unknown verb {args.verb}")
    return handler(args)

if __name__ == "__main__":
    sys.exit(main())
