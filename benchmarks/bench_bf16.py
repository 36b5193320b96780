"""Backbone precision benchmark: one image-encoder forward (backbone + FPN) in fp32 vs bf16 autocast,
with and without channels_last, median of ``--repeats`` forwards after one warm-up (no_grad, eval).

    python benchmarks/bench_bf16.py                          # R101 (nuscenes preset: caffe, DCN stages 3-4)
    python benchmarks/bench_bf16.py --set model.backbone.dcn_stages=[false,false,false,false]
    python benchmarks/bench_bf16.py --images 2 --hw 256 704 --repeats 3

Prints one line per setting and the speed-up over fp32; never asserts.
"""

from __future__ import annotations

import argparse

from harness import timeit


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="nuscenes")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--images", type=int, default=2)
    ap.add_argument("--hw", type=int, nargs=2, default=(256, 704))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--train", action="store_true", help="forward + backward of the sum of the outputs")
    args = ap.parse_args(argv)

    import torch

    import hybridocc  # noqa: F401  (compat shim before timm)
    from hybridocc.config import load_config
    from hybridocc.model.build import build_encoder

    torch.set_num_threads(args.threads)
    x = torch.randn(1, args.images, 3, *args.hw)
    base = None
    for name, bf16, cl in (("fp32", False, False), ("bf16", True, False), ("bf16+channels_last", True, True),
                           ("fp32+channels_last", False, True)):
        cfg = load_config(args.preset, overrides=[*args.overrides, f"runtime.channels_last={str(cl).lower()}"])
        torch.manual_seed(0)
        enc = build_encoder(cfg).train(args.train)

        def step(enc=enc, bf16=bf16):
            with torch.set_grad_enabled(args.train), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                feats = enc(x)
            if args.train:
                sum(f.float().sum() for f in feats).backward()

        med = float(timeit(step, repeats=args.repeats, warmup=1))
        base = base or med
        print(f"{name:20s} {med:7.3f} s (median of {args.repeats})  speed-up {base / med:.2f}x  "
              f"[{args.images} x {args.hw[0]}x{args.hw[1]}, {args.threads} threads, "
              f"{'forward+backward' if args.train else 'forward'}]", flush=True)


if __name__ == "__main__":
    main()
