"""Run every benchmark script in turn (``make bench``). Each prints its own numbers and ratios; those that
write results write ``benchmarks/results/<script>.json`` (benchmarks/harness.py), which the next run overwrites.

    python benchmarks/run_all.py                    # every script that needs no input, with its defaults
    python benchmarks/run_all.py --quick            # bench_ops / bench_model at their small sizes
    python benchmarks/run_all.py --checkpoint CKPT --data DIR   # + bench_candidates, bf16_parity, depth_breakdown
    python benchmarks/run_all.py --demo-data runs/demo/data     # + bench_demo_throughput (minutes of training)
    python benchmarks/run_all.py --only bench_fpn bench_bf16

Without inputs: bench_ops, bench_model (the real nuScenes keyframe and Occ3D frame of ../shared/fixtures),
bench_fpn, bench_bf16, profile_train_step and depth_floor (the rendered-depth floor of voxel occupancy, on
generated demo scenes). ``--checkpoint`` and ``--data`` (a trained checkpoint and its
dataset) add bench_candidates, bf16_parity and depth_breakdown (where the rendered NeRF depth goes wrong);
``--demo-data`` (the demo's synthetic dataset) adds
bench_demo_throughput. gpu_check.py is ``make gpu-check``, not run here. ``--quick`` and ``--device`` go to
the scripts that have them. Exit status 1 when a script failed (the others still run).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
NOT_RUN = ("harness", "run_all", "gpu_check")
"""Scripts of benchmarks/ that this does not run (the shared module, itself, ``make gpu-check``)."""


def plan(args: argparse.Namespace) -> list[tuple[str, list[str] | None, str]]:
    """(script, its arguments, or None where it cannot run with what was given, and why) for every benchmark."""
    quick = ["--quick"] if args.quick else []
    device = ["--device", args.device] if args.device else []
    trained = ["--checkpoint", args.checkpoint, "--data", args.data] if args.checkpoint and args.data else None
    return [
        ("bench_ops", [*quick, *device], ""),
        ("bench_model", [*quick, *device], ""),
        ("bench_fpn", [], ""),
        ("bench_bf16", [], ""),
        ("profile_train_step", device, ""),
        ("depth_floor", [], ""),
        ("bench_candidates", None if trained is None else [*trained, *device], "needs --checkpoint and --data"),
        ("bf16_parity", trained, "needs --checkpoint and --data"),
        ("depth_breakdown", trained, "needs --checkpoint and --data"),
        ("bench_demo_throughput", ["--data", args.demo_data] if args.demo_data else None,
         "needs --demo-data (the demo's dataset)"),
    ]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (bench_ops, bench_model)")
    ap.add_argument("--device", default=None, help="cpu or cuda (bench_ops, bench_model, profile_train_step, "
                                                   "bench_candidates; default: each script's)")
    ap.add_argument("--checkpoint", default=None, help="a trained checkpoint (bench_candidates, bf16_parity)")
    ap.add_argument("--data", default=None, help="its dataset (bench_candidates, bf16_parity)")
    ap.add_argument("--demo-data", default=None, help="the demo's synthetic dataset (bench_demo_throughput)")
    ap.add_argument("--only", nargs="+", default=None, metavar="SCRIPT", help="run only these (names without .py)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    steps = plan(args)
    names = [name for name, _, _ in steps]
    unknown = sorted(set(args.only or ()) - set(names))
    if unknown:
        raise SystemExit(f"--only: no benchmark {', '.join(unknown)} (choose from {', '.join(names)})")
    failed, skipped = [], []
    for name, script_args, why in steps:
        if args.only and name not in args.only:
            continue
        if script_args is None:
            skipped.append(f"{name} ({why})")
            continue
        print(f"== {name}.py {' '.join(script_args)}".rstrip(), flush=True)
        rc = subprocess.run([sys.executable, str(HERE / f"{name}.py"), *script_args], check=False).returncode
        if rc:
            failed.append(f"{name} (exit {rc})")
    if skipped:
        print(f"skipped: {', '.join(skipped)}")
    if failed:
        print(f"failed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
