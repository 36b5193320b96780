"""Small functions on 2 gloo processes: ``on_two_ranks(cases, folder)`` spawns the 2 processes once
(torch.multiprocessing, a ``file://`` rendezvous in ``folder``) and runs every case there, in turn, under the
process group; a case is ``"module:function"``, called with the rank, and what it returns comes back (through
``torch.save``) as ``{case: [rank 0's, rank 1's]}``. The cases share the processes' start-up (an interpreter
importing torch each), which is most of what such a check costs."""

from __future__ import annotations

import importlib
import os
from collections.abc import Sequence
from pathlib import Path

import torch
import torch.distributed as dist
import torch.multiprocessing as mp


def on_two_ranks(cases: Sequence[str], folder: Path) -> dict[str, list]:
    cases = tuple(cases)
    mp.spawn(_worker, args=(2, str(folder / "init"), str(folder), cases), nprocs=2, join=True)
    per_rank = [torch.load(folder / f"r{rank}.pt") for rank in range(2)]
    return {case: [out[case] for out in per_rank] for case in cases}


def _worker(rank: int, world: int, init_file: str, out_dir: str, cases: tuple[str, ...]) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        out = {}
        for case in cases:
            module, name = case.split(":")
            out[case] = getattr(importlib.import_module(module), name)(rank)
        torch.save(out, os.path.join(out_dir, f"r{rank}.pt"))
    finally:
        dist.destroy_process_group()
