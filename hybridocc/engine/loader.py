"""The DataLoaders of training and evaluation: :func:`collate`, seeded workers that ignore Ctrl-C, an
epoch-seeded generator, and the caller's sampler (:class:`~hybridocc.engine.distributed.ResumableSampler`)."""

from __future__ import annotations

import random
import signal

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from hybridocc.data.batch import collate


def seed_worker(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: seed python / numpy from torch's per-worker seed, and ignore SIGINT
    (the terminal sends Ctrl-C to the whole process group; the main process turns it into a clean stop,
    a dying worker would crash the loader)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    s = torch.initial_seed() % 2**32
    np.random.seed(s)
    random.seed(s)


def make_loader(dataset: Dataset, sampler: Sampler, batch_size: int, num_workers: int, seed: int = 0) -> DataLoader:
    """DataLoader over ``sampler``'s indices with :func:`collate` and :func:`seed_worker`; ``seed`` seeds
    the generator that gives each worker its torch seed. Workers are not persistent, so a dataset's
    ``set_epoch`` reaches them."""
    if batch_size < 1:
        raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
    if num_workers < 0:
        raise ValueError(f"num_workers: expected >= 0, got {num_workers}")
    g = torch.Generator().manual_seed(int(seed))
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers, collate_fn=collate,
                      worker_init_fn=seed_worker, generator=g, drop_last=False, persistent_workers=False)
