"""Where the demo's training step spends its time: a per-component timer over real training steps.

Builds the ``demo`` configuration exactly as ``python -m hybridocc.demo --procs 1`` trains it (``hybridocc.demo.demo_config``:
preset ``demo``, the demo's ``--set`` overrides on top; one process with the whole global batch, where the
demo's default on a 2-core CPU splits it over 2 data-parallel ranks), on a few synthetic
scenes generated into a temporary folder with the project's generator at the demo's size (grid ``small``,
the generator's image size; or ``--data`` an existing synthetic dataset such as runs/demo/data), and runs
``--warmup`` + ``--steps`` optimizer steps of the real :class:`~hybridocc.engine.trainer.Trainer`
(``forward_backward`` + ``train_step``, batch size, accumulation, bf16 and threads from the config). The
first ``--warmup`` steps are not measured. Each measured step is split into disjoint components:

- encoder: backbone + FPN forward;
- per level V1..V4: SCA (its spatial cross-attention layers), conv (the dense / sparse conv blocks), and
  transformer other (the rest of the level: feature transfer, embeddings, FFNs, norms, head, plans);
- per NeRF level V2..V4: sphere maps (``build_sphere``), rays (``forward_level``: ray selection, sampler,
  field, rendering, BCE samples), loss (``NerfLoss``) and propose (``propose``);
- forward other: the rest of the model's forward (proposal union, query sets, bookkeeping);
- criterion, backward (``Tensor.backward`` of the step's loss), optimizer (``train_step``: lr, clipping,
  the step's host read, AdamW, zero_grad, logging), and step other (the rest of ``forward_backward``).

Printed: a table of component, ms per step (mean over the measured steps), share of the step. Loading the
batch (dataset read + augmentation + collate, in the demo done by a loader worker alongside) is timed apart
and not part of the step. Also printed: the selected queries per sample of each sparse level and the field
points per sample that ``propose`` evaluated at each NeRF level (the machine-independent cost that
``model.nerf.proposals`` changes; read after each step, outside the timing). ``--profiler N`` also prints
torch.profiler's N most expensive CPU ops over the measured steps. The table also goes to
benchmarks/results/profile_train_step.json (``--json PATH``: there instead), which the next run overwrites.

Freshly initialised weights select every voxel (the level heads and the field start near occupancy 0.5),
so the query counts, and with them the sparse levels, the NeRF proposals and the backward, are those of
a saturated model; ``--checkpoint PATH`` (e.g. the demo's runs/demo/run/checkpoints/*.pt) starts from trained
weights instead (model and AdamW state; the architecture must be the one the overrides give).

    python benchmarks/profile_train_step.py                                  # 8 steps after 2 warm-up steps
    python benchmarks/profile_train_step.py --set model.nerf.proposals=paper --steps 4
    OMP_NUM_THREADS=1 nice -n 5 python benchmarks/profile_train_step.py --threads 1   # on a busy machine

Timing is wall clock in one process (``torch.cuda.synchronize`` around each component on a GPU, which
serialises it: the split is then exact but the total a little slower). Never asserts.
"""

from __future__ import annotations

import hybridocc  # noqa: F401  (compat shim before timm / torchvision)

import argparse
import contextlib
import statistics
import sys
import tempfile
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch

from harness import clock, median, result_path, shown, write_result

LEVEL_NAMES = ("V1", "V2", "V3", "V4")


@dataclass
class StepTimer:
    """Disjoint wall-time accounting: ``span(name)`` brackets a call; time spent in inner spans is charged
    to them and subtracted from the enclosing one (its *self* time), so the components add up to the step."""

    cuda: bool = False
    totals: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    _stack: list[list] = field(default_factory=list)  # [name, start, inner seconds]

    def _now(self) -> float:
        return clock("cuda" if self.cuda else None)

    @contextlib.contextmanager
    def span(self, name: str):
        entry = [name, self._now(), 0.0]
        self._stack.append(entry)
        try:
            yield
        finally:
            elapsed = self._now() - entry[1]
            self._stack.pop()
            self.totals[name] += elapsed - entry[2]
            if self._stack:
                self._stack[-1][2] += elapsed

    def wrap(self, name: str, fn: Callable) -> Callable:
        def timed(*args, **kwargs):
            with self.span(name):
                return fn(*args, **kwargs)
        timed.__wrapped__ = fn
        return timed

    def take(self) -> dict[str, float]:
        """The seconds per component since the last take (and reset)."""
        out = dict(self.totals)
        self.totals = defaultdict(float)
        return out


@dataclass
class Probe:
    """What the instrumented step saw besides time: the model outputs of the step (their per-level
    ``ProposalStats``, read after the step) and the field points ``propose`` evaluated per NeRF level."""

    outputs: list = field(default_factory=list)
    propose_points: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    def take(self) -> tuple[dict[str, int], dict[str, int]]:
        """-> (selected queries of each sparse level, field points of each NeRF level's propose), summed
        over the batches since the last take (and reset). Call after the step: nothing here is timed."""
        queries: dict[str, int] = defaultdict(int)
        for out in self.outputs:
            for l, level in enumerate(out.levels):
                if level.stats is not None:
                    queries[LEVEL_NAMES[l]] += int(level.stats.selected)
        points = dict(self.propose_points)
        self.outputs, self.propose_points = [], defaultdict(int)
        return dict(queries), points


def instrument(trainer, timer: StepTimer, probe: Probe | None = None) -> Callable[[], None]:
    """Wrap the model's components, the criterion, Tensor.backward and train_step with timer spans (instance
    attributes over the methods; nothing in hybridocc changes); ``probe`` collects the step's outputs and
    propose's field points. Returns the function that removes the wrappers."""
    model = trainer.model
    undo: list[Callable[[], None]] = []
    probe = Probe() if probe is None else probe

    def patch(obj, attr: str, name: str) -> None:
        had_own = attr in vars(obj)
        original = getattr(obj, attr)
        setattr(obj, attr, timer.wrap(name, original))
        undo.append(lambda: setattr(obj, attr, original) if had_own else delattr(obj, attr))

    model_forward = model.forward

    def forward_kept(*args, **kwargs):
        with timer.span("forward other"):
            out = model_forward(*args, **kwargs)
        probe.outputs.append(out)
        return out
    model.forward = forward_kept
    undo.append(lambda: delattr(model, "forward"))
    patch(model.encoder, "forward", "encoder")
    if model.transformer is not None:
        for l, level in enumerate(model.transformer):
            v = LEVEL_NAMES[l]
            patch(level, "forward", f"{v} transformer other")
            for layer in level.layers:
                patch(layer.cross_attn, "forward", f"{v} SCA")
                if getattr(layer, "conv", None) is not None:
                    kind = type(layer.conv).__name__.replace("ConvBlock", "").lower() or "conv"
                    patch(layer.conv, "forward", f"{v} conv ({kind})")
    branch = model.branch
    if branch is not None:
        current = {"level": None, "in_propose": False}
        forward = branch.forward

        def tracked(level, *args, **kwargs):  # the branch's calls know their model level through this
            current["level"] = LEVEL_NAMES[level]
            try:
                return forward(level, *args, **kwargs)
            finally:
                current["level"] = None

        branch.forward = tracked
        undo.append(lambda: delattr(branch, "forward"))
        for attr, label in (("build_sphere", "NeRF sphere maps"), ("forward_level", "NeRF rays"),
                            ("propose", "NeRF propose")):
            original = getattr(branch, attr)

            def per_level(*args, _fn=original, _label=label, **kwargs):
                with timer.span(f"{current['level'] or '?'} {_label}"):
                    return _fn(*args, **kwargs)
            setattr(branch, attr, per_level)
            undo.append(lambda _attr=attr: delattr(branch, _attr))
        evaluate = branch._evaluate

        def counted_evaluate(fld, sphere, camera, points):  # field points inside propose (a shape: no sync)
            if current["in_propose"]:
                probe.propose_points[current["level"]] += int(points.reshape(-1, 3).shape[0])
            return evaluate(fld, sphere, camera, points)
        branch._evaluate = counted_evaluate
        undo.append(lambda: delattr(branch, "_evaluate"))
        propose_timed = branch.propose

        def propose_flagged(*args, **kwargs):
            current["in_propose"] = True
            probe.propose_points.setdefault(current["level"], 0)  # a level whose candidates are all skipped counts 0
            try:
                return propose_timed(*args, **kwargs)
            finally:
                current["in_propose"] = False
        branch.propose = propose_flagged  # its removal is the propose entry's above (an instance attribute)
        loss = branch.loss

        def timed_loss(*args, **kwargs):
            with timer.span(f"{current['level'] or '?'} NeRF loss"):
                return loss(*args, **kwargs)
        branch.loss = timed_loss
        undo.append(lambda: setattr(branch, "loss", loss))
    criterion = trainer.criterion
    trainer.criterion = timer.wrap("criterion", criterion)
    undo.append(lambda: setattr(trainer, "criterion", criterion))
    backward = torch.Tensor.backward
    torch.Tensor.backward = timer.wrap("backward", backward)
    undo.append(lambda: setattr(torch.Tensor, "backward", backward))
    patch(trainer, "train_step", "optimizer")
    patch(trainer, "forward_backward", "step other")

    def remove() -> None:
        for fn in reversed(undo):
            fn()
    return remove


def component_order(name: str) -> tuple:
    """encoder, then per level (V1..V4) its transformer and NeRF parts, then the step's tail."""
    tail = ("forward other", "criterion", "backward", "optimizer", "step other")
    if name == "encoder":
        return (0, 0, 0)
    if name in tail:
        return (2, tail.index(name), 0)
    level, _, part = name.partition(" ")
    parts = ("SCA", "conv", "transformer other", "NeRF sphere maps", "NeRF rays", "NeRF loss", "NeRF propose")
    rank = next((i for i, p in enumerate(parts) if part.startswith(p)), len(parts))
    return (1, LEVEL_NAMES.index(level) if level in LEVEL_NAMES else 9, rank)


def format_table(ms: dict[str, float], title: str) -> str:
    total = sum(ms.values())
    rows = [title, f"{'component':34s} {'ms/step':>10s} {'share':>7s}", "-" * 53]
    for name in sorted(ms, key=component_order):
        rows.append(f"{name:34s} {ms[name]:10.1f} {100 * ms[name] / total:6.1f}%")
    rows.append("-" * 53)
    rows.append(f"{'step total':34s} {total:10.1f} {100.0:6.1f}%")
    return "\n".join(rows)


def load_weights(trainer, path: str) -> None:
    """The model (and, when stored, AdamW) state of checkpoint ``path`` into the trainer; a checkpoint of
    another architecture is a clear error."""
    from hybridocc.engine.checkpoint import load_checkpoint
    from hybridocc.engine.trainer import load_optimizer_state

    ckpt = load_checkpoint(path, map_location=trainer.info.device)
    try:
        trainer.model.load_state_dict(ckpt["model"])
        if "optimizer" in ckpt:
            load_optimizer_state(trainer.optimizer, ckpt["optimizer"])
    except (RuntimeError, ValueError, KeyError) as exc:
        raise SystemExit(f"--checkpoint {path}: does not fit the profiled configuration (--set overrides must "
                         f"give the checkpoint's architecture): {str(exc).splitlines()[0]}") from None
    print(f"weights from {path} (step {ckpt.get('step', '?')})", flush=True)


def resolved(cfg, overrides: list[str]) -> dict[str, str]:
    """The config's value at each ``--set`` key after loading (to show that the override reached it)."""
    out = {}
    for item in overrides:
        key = item.split("=", 1)[0].strip()
        value = cfg
        for part in key.split("."):
            value = getattr(value, part, None) if not isinstance(value, dict) else value.get(part)
        out[key] = repr(value)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=8, help="measured optimizer steps (default 8)")
    ap.add_argument("--warmup", type=int, default=2, help="unmeasured optimizer steps first (default 2)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="config override on top of the demo's (repeatable), e.g. model.nerf.proposals=paper")
    ap.add_argument("--data", default=None, help="an existing synthetic dataset (default: generate --scenes)")
    ap.add_argument("--scenes", type=int, default=4, help="training scenes to generate (default 4; +1 val)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (default: the config's train.threads)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--checkpoint", default=None, help="start from these weights (a hybridocc checkpoint of this "
                                                        "configuration, e.g. the demo's); default: fresh init")
    ap.add_argument("--profiler", type=int, default=0, metavar="N",
                    help="also print torch.profiler's N most expensive CPU ops (self time) over the measured steps")
    ap.add_argument("--json", default=str(result_path("profile_train_step")), metavar="PATH",
                    help="write the table as JSON here (default benchmarks/results/profile_train_step.json)")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.warmup < 0 or args.scenes < 1:
        ap.error(f"need --steps >= 1, --warmup >= 0, --scenes >= 1; got {args.steps}, {args.warmup}, {args.scenes}")

    from hybridocc.data.batch import collate
    from hybridocc.demo import demo_config
    from hybridocc.engine.distributed import init_distributed
    from hybridocc.engine.logging import RunLogger
    from hybridocc.engine.trainer import Trainer, TrainOptions, set_deterministic
    from hybridocc.geometry import grid_by_name
    from hybridocc.synth import generate_dataset

    with tempfile.TemporaryDirectory(prefix="profile_train_step_") as tmp:
        tmp_dir = Path(tmp)
        if args.data is None:
            data_dir = tmp_dir / "data"
            t0 = clock()
            generate_dataset(data_dir, args.scenes, 1, args.seed, grid_by_name("small"), workers=1, progress=False)
            print(f"generated {args.scenes}+1 synthetic scenes (grid small) in {clock() - t0:.1f} s",
                  flush=True)
        else:
            data_dir = Path(args.data)
        total_steps = args.warmup + args.steps
        cfg = demo_config(data_dir, total_steps, [*args.overrides, "train.check_samples=0"])
        t = cfg.train
        info = init_distributed(args.device)
        trainer = Trainer(cfg, tmp_dir / "run", str(data_dir), TrainOptions(progress=False), info)
        trainer.logger = RunLogger(tmp_dir / "run", enabled=True, tensorboard=False)
        if args.checkpoint:
            load_weights(trainer, args.checkpoint)
        threads = args.threads if args.threads > 0 else t.threads
        prev_threads = torch.get_num_threads()
        if threads > 0:
            torch.set_num_threads(threads)
        prev_det = set_deterministic(t.deterministic, info.device)
        timer = StepTimer(cuda=info.device.type == "cuda")
        probe = Probe()
        remove = instrument(trainer, timer, probe)
        n_train = len(trainer.train_set)
        order = torch.randperm(n_train, generator=torch.Generator().manual_seed(args.seed)).tolist()
        per_step: list[dict[str, float]] = []
        queries: list[dict[str, int]] = []
        points: list[dict[str, int]] = []
        load_s: list[float] = []
        step_wall: list[float] = []
        cursor = 0
        prof = None
        try:
            trainer.model.train()
            for step in range(total_steps):
                measured = step >= args.warmup
                if measured and args.profiler and prof is None:
                    prof = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU])
                    prof.__enter__()
                micro_batches = []
                t0 = clock()
                for _ in range(t.accumulate):
                    idx = [order[(cursor + i) % n_train] for i in range(t.batch_size)]
                    cursor += t.batch_size
                    micro_batches.append(collate([trainer.train_set[i] for i in idx]).to(info.device))
                load = clock() - t0
                timer.take()
                probe.take()
                t0 = clock()
                for m, batch in enumerate(micro_batches):
                    trainer.forward_backward(batch, m + 1 == t.accumulate)
                trainer.train_step()
                wall = clock("cuda" if timer.cuda else None) - t0
                parts = timer.take()
                q, pts = probe.take()
                if measured:
                    per_step.append(parts)
                    queries.append(q)
                    points.append(pts)
                    load_s.append(load)
                    step_wall.append(wall)
                print(f"step {step + 1}/{total_steps}{'' if measured else ' (warm-up)'}: {1000 * wall:.0f} ms",
                      flush=True)
        finally:
            if prof is not None:
                prof.__exit__(None, None, None)
            remove()
            trainer.logger.close()
            torch.use_deterministic_algorithms(prev_det[0], warn_only=prev_det[1])
            torch.set_num_threads(prev_threads)
            if trainer.lock is not None:
                trainer.lock.release()

        names = sorted({k for p in per_step for k in p}, key=component_order)
        ms = {k: 1000 * statistics.fmean(p.get(k, 0.0) for p in per_step) for k in names}
        overrides = " ".join(f"{k}={v}" for k, v in resolved(cfg, args.overrides).items()) or "(none)"
        title = (f"demo training step (preset synthetic + demo overrides; --set {overrides}), batch {t.batch_size} x "
                 f"accumulate {t.accumulate}, bf16={t.bf16}, {threads or prev_threads} thread(s), {info.device}; "
                 f"mean of {args.steps} steps after {args.warmup} warm-up")
        from hybridocc.ops.precision import describe_machine, machine_info

        machine = machine_info()
        print()
        print(format_table(ms, title))
        print(f"{'machine':34s} {describe_machine(machine)}")
        wall_ms = 1000 * statistics.fmean(step_wall)
        print(f"{'wall per step (incl. timers)':34s} {wall_ms:10.1f}   median {1000 * median(step_wall):.1f}, "
              f"min {1000 * min(step_wall):.1f}, max {1000 * max(step_wall):.1f}")
        samples = t.batch_size * t.accumulate
        print(f"{'throughput':34s} {1000 * samples / wall_ms:10.2f} samples/s (step only)")
        print(f"{'batch loading (apart)':34s} {1000 * statistics.fmean(load_s):10.1f} ms/step (not in the step)")
        q_mean = {k: statistics.fmean(q.get(k, 0) for q in queries) / samples for k in sorted({k for q in queries for k in q})}
        p_mean = {k: statistics.fmean(p.get(k, 0) for p in points) / samples for k in sorted({k for p in points for k in p})}
        if q_mean:
            print(f"{'queries per sample':34s} " + ", ".join(f"{k} {v:.0f}" for k, v in q_mean.items()))
        if p_mean:
            print(f"{'propose field points per sample':34s} " + ", ".join(f"{k} {v:.0f}" for k, v in p_mean.items())
                  + f" (total {sum(p_mean.values()):.0f})")
        if prof is not None:
            print()
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.profiler))
        write_result(args.json, {
            "overrides": args.overrides, "resolved": resolved(cfg, args.overrides), "steps": args.steps,
            "warmup": args.warmup, "threads": threads or prev_threads,
            "batch_size": t.batch_size, "accumulate": t.accumulate, "device": str(info.device),
            "components_ms": ms, "step_ms": sum(ms.values()), "wall_ms": [1000 * s for s in step_wall],
            "load_ms": 1000 * statistics.fmean(load_s), "queries_per_sample": q_mean,
            "propose_points_per_sample": p_mean, "machine": machine})
        print(f"wrote {shown(args.json)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
