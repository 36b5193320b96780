"""Host syncs of one training step: counted on CPU and bounded.

A host sync is a call that needs a tensor's value on the host: ``Tensor.item``, ``bool(t)``, ``int(t)``,
``float(t)``, ``t.__index__``, ``t.tolist()``, ``t.cpu()``, ``t.numpy()``. On a GPU each one waits for the
device to finish everything queued before it. The test patches those methods with counting wrappers and
runs one optimizer step of the real :class:`~hybridocc.engine.trainer.Trainer` on CPU (preset ``synthetic``
with the tiny test overrides: 2 cameras at 64 x 96, 32 x 32 x 8 grid, 2 / 2 / 1 / 2 SCA layers, NeRF branch
on, batch 1). It counts the calls made directly from hybridocc's code (the immediate caller's file is under
``hybridocc/``); torch's own internals are not counted (e.g. AdamW's ``.item()`` on its CPU step counters,
which is no device sync).

Counted: 11 per step (plain and log steps alike), with the sphere geometry shared by the NeRF levels;
all of them one per level or per step by design: the longest
camera group of each level's re-batching (4, it sizes the padded tensor), the sphere-map size (1 per step,
a shape: the cameras' ``SphereGeometry`` is worked out once per forward for the 3 NeRF levels), the
per-offset pair counts of each sparse level's rulebook (3; they replace 26 masked selections per
rulebook, syncs this method does not see), the query cap of the capped levels (2, right before
``QuerySet.from_mask``'s nonzero, which syncs anyway) and the trainer's one read per optimizer step
(grad norm + non-finite flag; the loss terms join it on log steps).

Not counted by this method, and inherent to sparsity: the syncs hidden inside torch ops whose output size
depends on the data (``nonzero`` in ``QuerySet.from_mask``, in the re-batching and in the sparse-conv
rulebook, boolean-mask indexing, ``repeat_interleave`` without ``output_size``).
``torch.cuda.set_sync_debug_mode`` sees those too: the CUDA test below reports them (skipped without CUDA).
"""

from __future__ import annotations

import collections
from pathlib import Path

import pytest
import torch

from tests.helpers.engine_data import GRID_HI, GRID_LO, GRID_SHAPE, IMAGE_HW, engine_config
from tests.helpers.sync_counter import PACKAGE_DIR, SYNC_METHODS, count_host_syncs

MAX_SYNCS_PLAIN_STEP = 13
"""Bound on the counted syncs of a step that writes no log record (11 with one sphere geometry per forward;
bound = 11 + 2)."""
MAX_SYNCS_LOG_STEP = 13
"""Bound on the counted syncs of a step that writes its log record (the loss terms ride on the step's read)."""
MAX_CUDA_SYNCS_STEP = 120
"""Bound on what ``torch.cuda.set_sync_debug_mode`` reports for one step (nonzero-type syncs included).
Not measured on a GPU: a GPU run should tighten it."""


def test_the_counter_sees_each_kind_of_sync():
    """The patched methods count calls made from hybridocc code (here: code compiled under its folder) only."""
    before = {name: getattr(torch.Tensor, name) for name in SYNC_METHODS}
    t = torch.tensor([1.5, 2.0])
    code = compile("(t[0].item(), bool(t[0]), int(t[0]), float(t[0]), t.tolist(), t.cpu(), t.numpy(), "
                   "[0, 1, 2][t.long()[0]])", PACKAGE_DIR + "fake_module.py", "eval")
    with count_host_syncs() as counts:
        eval(code, {"t": t})
        t[0].item()  # from this test file: not counted
    kinds = collections.Counter(k.split()[1] for k, v in counts.items() for _ in range(v))
    assert kinds == {"item": 1, "__bool__": 1, "__int__": 1, "__float__": 1, "tolist": 1, "cpu": 1, "numpy": 1,
                     "__index__": 1}
    assert all(k.startswith("fake_module.py:1 ") for k in counts)
    assert all(getattr(torch.Tensor, name) is fn for name, fn in before.items())  # restored


@pytest.fixture
def one_thread():
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


def _trainer(tmp_path: Path, device: str = "cpu"):
    from hybridocc.engine.distributed import init_distributed
    from hybridocc.engine.logging import RunLogger
    from hybridocc.engine.trainer import Trainer, TrainOptions
    from hybridocc.geometry import VoxelGrid
    from hybridocc.synth import generate_dataset

    data = tmp_path / "data"
    generate_dataset(data, 2, 1, 0, VoxelGrid(tuple(GRID_LO), tuple(GRID_HI), GRID_SHAPE), image_hw=IMAGE_HW,
                     workers=1, progress=False)
    cfg = engine_config("model.nerf.enabled=true", "model.transformer.num_layers=[2, 2, 1, 2]", "train.log_every=3",
                        "train.max_steps=10", "train.check_samples=0")
    trainer = Trainer(cfg, tmp_path / "run", str(data), TrainOptions(progress=False), init_distributed(device))
    trainer.logger = RunLogger(tmp_path / "run", enabled=True, tensorboard=False)
    trainer.model.train()
    return trainer


def _summary(counts: collections.Counter) -> str:
    return f"{sum(counts.values())} syncs:\n" + "\n".join(f"  {v:4d}  {k}" for k, v in counts.most_common())


def test_one_training_step_has_few_host_syncs(tmp_path, one_thread):
    from hybridocc.data.batch import collate

    trainer = _trainer(tmp_path)
    batch = collate([trainer.train_set[0]])
    assert trainer.info.device.type == "cpu" and trainer.cfg.train.log_every == 3
    trainer.forward_backward(batch, True)  # step 1: warm-up (lazy caches) and always a log step
    trainer.train_step()
    with count_host_syncs() as plain:  # step 2: no log record (log_every = 3)
        trainer.forward_backward(batch, True)
        trainer.train_step()
    with count_host_syncs() as logged:  # step 3: writes its log record
        trainer.forward_backward(batch, True)
        trainer.train_step()
    trainer.logger.close()
    print("plain step:", _summary(plain))
    print("log step:", _summary(logged))
    assert sum(plain.values()) <= MAX_SYNCS_PLAIN_STEP, _summary(plain)
    assert sum(logged.values()) <= MAX_SYNCS_LOG_STEP, _summary(logged)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (torch.cuda.set_sync_debug_mode)")
def test_one_training_step_on_cuda_syncs_little(tmp_path):
    """What CUDA itself reports as synchronizing for one plain step, nonzero-type syncs included."""
    import warnings

    from hybridocc.data.batch import collate

    trainer = _trainer(tmp_path, "cuda")
    batch = collate([trainer.train_set[0]]).to(trainer.info.device)
    trainer.forward_backward(batch, True)  # step 1 (warm-up, log step)
    trainer.train_step()
    torch.cuda.synchronize()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            trainer.forward_backward(batch, True)
            trainer.train_step()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    trainer.logger.close()
    sites = collections.Counter(f"{w.filename.replace(PACKAGE_DIR, '')}:{w.lineno}" for w in caught
                                if "synchroniz" in str(w.message))
    print("cuda step:", _summary(sites))
    assert sum(sites.values()) <= MAX_CUDA_SYNCS_STEP, _summary(sites)
