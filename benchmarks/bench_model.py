"""Model benchmark: HybridOcc vs the SurroundOcc baseline, per component, on the REAL nuScenes keyframe.

Each configuration runs in its own subprocess (so peak RSS is its own). Timing is wall-clock of one
inference forward (random weights, no_grad) on 6 x 928 x 1600 input; components are timed by wrapping
the encoder (backbone + FPN), the Transformer levels and the NeRF branch. Peak memory per component uses
Linux's VmHWM, reset before each component (/proc/self/clear_refs = 5). Prints ratios, never asserts.

    python benchmarks/bench_model.py                 # nuscenes (resnet field), nuscenes (tiny field), surroundocc
    python benchmarks/bench_model.py --quick         # a small input (2 cams, 256x704) for a fast look
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
KEYFRAME = ROOT / ".." / "shared" / "fixtures" / "mmdetection3d" / "demo" / "data" / "nuscenes"

CONFIGS = {
    "hybridocc-resnet": ("nuscenes", []),
    "hybridocc-tiny": ("nuscenes", ["model.nerf.field=tiny", "model.nerf.width=64", "model.nerf.num_blocks=2"]),
    "surroundocc": ("surroundocc", []),
}


def _vm(key: str) -> float:
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) / 1024 / 1024  # GiB
    return float("nan")


def _reset_peak() -> None:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


def child(name: str, quick: bool, threads: int) -> dict:
    import torch

    from hybridocc.config import load_config
    from hybridocc.data.batch import collate
    from hybridocc.data.datasets import NuScenesOccDataset
    from hybridocc.model.build import build_model, input_pad_divisor

    torch.set_num_threads(threads)
    preset, extra = CONFIGS[name]
    overrides = list(extra)
    if quick:
        overrides += ["data.image_hw=[256, 704]"]
    cfg = load_config(preset, overrides=overrides)
    pkl = next(KEYFRAME.glob("*.pkl"))
    d = cfg.data
    ds = NuScenesOccDataset(pkl, str(KEYFRAME), tuple(d.grid.shape), d.num_classes, tuple(d.cameras), d.image_hw,
                            input_pad_divisor(cfg), tuple(d.mean), tuple(d.std), d.to_rgb, False, d.depth_max,
                            load_gt=False)
    batch = collate([ds[0]])
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    params = sum(p.numel() for p in model.parameters())
    timings: dict[str, float] = {}
    peaks: dict[str, float] = {}

    def wrap(obj, attr, key):
        fn = getattr(obj, attr)

        def timed(*a, **k):
            _reset_peak()
            t0 = time.perf_counter()
            out = fn(*a, **k)
            timings[key] = timings.get(key, 0.0) + time.perf_counter() - t0
            peaks[key] = max(peaks.get(key, 0.0), _vm("VmHWM"))
            return out

        setattr(obj, attr, timed)

    wrap(model.encoder, "forward", "backbone+fpn")
    if getattr(model, "transformer", None) is not None:
        for i, lv in enumerate(model.transformer):
            wrap(lv, "forward", f"transformer_V{i + 1}")
    if getattr(model, "branch", None) is not None:
        wrap(model.branch, "propose", "nerf_propose")
    if hasattr(model, "volume"):
        wrap(model.volume, "forward", "surroundocc_volume")
    _reset_peak()
    t0 = time.perf_counter()
    with torch.no_grad():
        out = model(batch)
    total = time.perf_counter() - t0
    # each component resets the high-water mark, so the run's peak is the largest of theirs and the tail's
    peak = max([_vm("VmHWM"), *peaks.values()])
    res = {"name": name, "params_M": params / 1e6, "total_s": total, "peak_rss_GiB": peak,
           "component_s": timings, "component_peak_GiB": peaks, "input": list(batch.images.shape),
           "queries": [None if lv.queries is None else lv.queries.size for lv in out.levels]}
    if any(lv.stats is not None for lv in out.levels):
        res["proposals"] = [vars(lv.stats) for lv in out.levels if lv.stats is not None]
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--only", nargs="*", default=list(CONFIGS))
    ap.add_argument("--json")
    ap.add_argument("--child")
    args = ap.parse_args()
    if args.child:
        print("RESULT " + json.dumps(child(args.child, args.quick, args.threads)))
        return
    results = []
    for name in args.only:
        cmd = [sys.executable, __file__, "--child", name, "--threads", str(args.threads)] + (["--quick"] if args.quick else [])
        proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": str(args.threads)})
        line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
        if not line:
            print(f"{name}: failed\n{proc.stderr[-2000:]}")
            continue
        r = json.loads(line[0][7:])
        results.append(r)
        comps = ", ".join(f"{k} {v:.1f}s/{r['component_peak_GiB'].get(k, 0):.1f}GiB" for k, v in r["component_s"].items())
        print(f"{name:18s} params {r['params_M']:.1f}M  forward {r['total_s']:.1f}s  peak RSS {r['peak_rss_GiB']:.2f} GiB  "
              f"queries {r['queries']}\n    {comps}")
    base = next((r for r in results if r["name"] == "surroundocc"), None)
    if base:
        for r in results:
            if r is base:
                continue
            print(f"ratio {r['name']}/surroundocc: time {r['total_s'] / base['total_s']:.2f}x, "
                  f"peak RSS {r['peak_rss_GiB'] / base['peak_rss_GiB']:.2f}x, params {r['params_M'] / base['params_M']:.2f}x")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
