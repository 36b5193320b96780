"""The two FPNs of the nuScenes comparison, apart from everything else: HybridOcc's (preset ``nuscenes``:
the paper's 256 channels x 4 levels) against the baseline's (preset ``surroundocc``: SurroundOcc's 512 x 3),
on the same random ResNet-101 C3..C5 features of 6 cameras at 960x1600, one process, configs in turn, one
warm-up then ``--repeats`` timed forwards each, medians printed.

``bench_model.py`` times backbone + FPN together per process, where the process-to-process spread of the
ResNet-101 (about ±10 s fp32 on a 2-core VM) hides the part that really differs; this gives that part.

    python benchmarks/bench_fpn.py                       # fp32, 3 repeats
    python benchmarks/bench_fpn.py --precision bf16 --hw 464 800

Never asserts; prints one line per FPN and the difference.
"""

from __future__ import annotations

import hybridocc  # noqa: F401  (compat shim before timm / torchvision)

import argparse

import torch

from harness import median, timeit_alternating

PRESETS = ("nuscenes", "surroundocc")


def build_fpns() -> tuple[dict[str, torch.nn.Module], list[int], list[int]]:
    """The FPN of each preset (eval mode) and the backbone's channels / strides they read (the same)."""
    from hybridocc.config import load_config
    from hybridocc.model.build import build_encoder

    fpns, chans, strides = {}, None, None
    for name in PRESETS:
        enc = build_encoder(load_config(name)).eval()
        fpns[name] = enc.fpn
        chans, strides = list(enc.backbone.channels), list(enc.backbone.strides)
    return fpns, chans, strides


def time_fpns(precision: str, hw: tuple[int, int], cams: int, repeats: int) -> dict[str, list[float]]:
    fpns, chans, strides = build_fpns()
    feats = [torch.randn(cams, c, hw[0] // s, hw[1] // s) for c, s in zip(chans, strides)]
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16")
    with torch.no_grad(), autocast:  # one warm-up each, then the FPNs in turn
        timings = timeit_alternating([lambda f=f: f(feats) for f in fpns.values()], repeats=repeats, warmup=1)
    return {name: t.walls for name, t in zip(fpns, timings)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    ap.add_argument("--hw", type=int, nargs=2, default=(960, 1600), metavar=("H", "W"), help="padded image size")
    ap.add_argument("--cams", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    times = time_fpns(a.precision, tuple(a.hw), a.cams, a.repeats)
    med = {k: median(v) for k, v in times.items()}
    for k, v in times.items():
        print(f"{a.precision} FPN of preset {k:12s} median {med[k]:.2f} s  ({', '.join(f'{x:.2f}' for x in v)})")
    print(f"surroundocc - nuscenes: {med['surroundocc'] - med['nuscenes']:+.2f} s "
          f"({med['surroundocc'] / med['nuscenes']:.2f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
