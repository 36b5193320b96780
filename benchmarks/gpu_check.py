"""One command that answers whether the GPU path works (``make gpu-check``), in at most ``--budget`` seconds.

On a machine where torch sees no CUDA device it prints one line saying so and exits 0. On a CUDA machine it
runs these stages, each in a subprocess with its own timeout (cut to what is left of the budget, 570 s by
default, so the whole check ends within 10 minutes), and writes ONE JSON (``--json``, default
``benchmarks/results/gpu_check.json``, which the next check overwrites) with every stage's status (ok / failed /
timeout / skipped), wall time and results:

1. ``probe``: torch, CUDA and the device (name, capability, memory, bf16 support).
2. ``venv``: a virtual environment of its own (``--system-site-packages``, so the machine's CUDA torch is
   reused) with ``pip install -e .[cuda,test]`` (spconv's CUDA wheel); offline, hybridocc alone is installed
   (``--no-deps``) and the checks run on without spconv, which the JSON says.
3. ``train_spconv``, ``train_torch``: 20 steps of the ``synthetic`` preset on the GPU (a fresh ``hybridocc
   synth`` benchmark, same seed) with ``runtime.conv_backend=spconv`` and ``=torch``; their losses
   must agree: step 1 within :data:`FIRST_STEP_RTOL` (same weights and batch: only the sparse-conv kernels
   differ) and every step within :data:`STEP_RTOL` (20 AdamW steps of float32 rounding apart).
4. ``bench_fp32``, ``bench_bf16``: ``benchmarks/bench_model.py --device cuda`` (HybridOcc and the SurroundOcc
   baseline at nuScenes scale, inference): times and ``peak_gpu_gib``.
5. ``paper_step``: one paper-scale training step (``bench_model.py --device cuda --train``, the ``nuscenes``
   preset: R101-DCN, 6 x 900x1600 cameras, 200x200x16): step time and peak GPU memory.
6. ``cuda_tests``: the test files that exercise CUDA (they run their CUDA cases where torch sees a GPU).
7. ``suite``: the whole test suite, in what is left of the budget (its pass / fail counts so far if cut).

    python benchmarks/gpu_check.py                      # or: make gpu-check
    python benchmarks/gpu_check.py --budget 300 --json gpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from harness import result_path, write_result

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BUDGET_S = 570.0
"""Whole check, seconds: 30 s under the 10 minutes a GPU call may last."""
TRAIN_STEPS = 20
FIRST_STEP_RTOL = 1e-3
"""|loss_spconv - loss_torch| / |loss_torch| allowed at step 1 (same weights, same batch)."""
STEP_RTOL = 5e-2
"""The same at every one of the 20 steps (the two runs drift apart by float32 rounding only)."""
STAGE_CAPS_S: dict[str, float] = {
    "probe": 60, "venv": 150, "synth": 60, "train_spconv": 90, "train_torch": 90, "bench_fp32": 100,
    "bench_bf16": 100, "paper_step": 150, "cuda_tests": 150, "suite": 600,
}
"""Longest each stage may run (each is also cut to what is left of the budget)."""
MIN_STAGE_S = 15.0
"""A stage that would get less than this is skipped (said in the JSON)."""

_PROBE = r"""
import json, sys
try:
    import torch
except Exception as exc:
    print(json.dumps({"torch": None, "cuda": False, "why": f"torch is not importable ({type(exc).__name__}: {exc})"}))
    sys.exit(0)
out = {"torch": torch.__version__, "cuda_build": torch.version.cuda, "cuda": bool(torch.cuda.is_available())}
if out["cuda"]:
    p = torch.cuda.get_device_properties(0)
    out.update(device=p.name, capability=list(torch.cuda.get_device_capability(0)), devices=torch.cuda.device_count(),
               memory_gib=round(p.total_memory / 2**30, 2), bf16=bool(torch.cuda.is_bf16_supported()))
print(json.dumps(out))
"""


# ------------------------------------------------------------------------------------------ stages
@dataclass
class StageResult:
    """What one stage did: status ok | failed | timeout | skipped, wall seconds, the command's output tail."""

    status: str
    wall_s: float = 0.0
    detail: str = ""
    data: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"status": self.status, "wall_s": round(self.wall_s, 2), "detail": self.detail, **self.data}


class Budget:
    """A deadline shared by the stages: ``timeout(stage)`` = min(its cap, seconds left - a reserve)."""

    def __init__(self, total_s: float, reserve_s: float = 5.0, clock=time.monotonic) -> None:
        self.clock = clock
        self.deadline = clock() + float(total_s)
        self.reserve_s = float(reserve_s)

    def left(self) -> float:
        return self.deadline - self.clock() - self.reserve_s

    def timeout(self, stage: str) -> float:
        return max(0.0, min(STAGE_CAPS_S.get(stage, 60.0), self.left()))


def tail(text: str, lines: int = 6, width: int = 400) -> str:
    """The last non-empty lines of ``text``, joined by ' | ', at most ``width`` characters."""
    kept = [ln.strip() for ln in (text or "").splitlines() if ln.strip()][-lines:]
    joined = " | ".join(kept)
    return joined if len(joined) <= width else "..." + joined[-width:]


def run_stage(cmd: list[str], timeout_s: float, env: dict[str, str] | None = None, cwd: Path = ROOT,
              min_s: float = MIN_STAGE_S) -> StageResult:
    """Run ``cmd`` with a timeout -> ok (exit 0) / failed / timeout; ``data["output"]`` holds stdout + stderr.
    Skipped without running when ``timeout_s`` < ``min_s``."""
    if timeout_s < min_s:
        return StageResult("skipped", 0.0, f"not run: {timeout_s:.0f} s of the budget left")
    t0 = time.monotonic()
    try:
        proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired as exc:
        out = (exc.stdout or b"") + (exc.stderr or b"")
        text = out.decode(errors="replace") if isinstance(out, bytes) else str(out)
        return StageResult("timeout", time.monotonic() - t0, f"stopped after {timeout_s:.0f} s: {tail(text)}",
                           {"output": text})
    except OSError as exc:
        return StageResult("failed", time.monotonic() - t0, f"{cmd[0]}: {exc.strerror or exc}")
    text = (proc.stdout or "") + (proc.stderr or "")
    status = "ok" if proc.returncode == 0 else "failed"
    detail = "" if status == "ok" else f"exit code {proc.returncode}: {tail(text)}"
    return StageResult(status, time.monotonic() - t0, detail, {"output": text})


_COUNTS = re.compile(r"(\d+) (passed|failed|skipped|errors?|xfailed|xpassed|deselected)")


def pytest_counts(text: str) -> dict[str, int]:
    """pytest's summary ("3 failed, 860 passed, 4 skipped in ...") -> {"passed": 860, ...}; for a run cut
    short, the number of test results its progress lines show (``.`` passed, ``F`` failed, ``s`` skipped,
    ``E`` errors)."""
    summary = [ln for ln in text.splitlines() if re.search(r"\d+ (passed|failed)", ln) and " in " in ln]
    if summary:
        out: dict[str, int] = {}
        for n, kind in _COUNTS.findall(summary[-1]):
            out["errors" if kind.startswith("error") else kind] = int(n)
        return out
    progress = "".join(m.group(1) for m in re.finditer(r"^([.FsEx]+)\s*(?:\[\s*\d+%\])?\s*$", text, re.M))
    return {"passed": progress.count("."), "failed": progress.count("F"), "skipped": progress.count("s"),
            "errors": progress.count("E"), "partial": 1}


def train_losses(log_path: Path) -> dict[int, float]:
    """{step: total loss} of the ``train`` records of a run's log.jsonl."""
    out: dict[int, float] = {}
    for line in log_path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if rec.get("kind") == "train" and isinstance(rec.get("total"), (int, float)):
            out[int(rec["step"])] = float(rec["total"])
    return out


def compare_losses(a: dict[int, float], b: dict[int, float], first_rtol: float = FIRST_STEP_RTOL,
                   step_rtol: float = STEP_RTOL) -> dict[str, Any]:
    """Losses of two runs step by step -> {"agree", "steps", "first_step_rel", "max_rel", "max_rel_step",
    "first_rtol", "step_rtol"}: agree when both have the same steps, the first within ``first_rtol`` and
    every one within ``step_rtol`` (relative to ``b``)."""
    steps = sorted(set(a) & set(b))
    rel = {s: abs(a[s] - b[s]) / max(abs(b[s]), 1e-12) for s in steps}
    worst = max(rel, key=rel.get) if rel else None
    agree = bool(steps) and set(a) == set(b) and rel[steps[0]] <= first_rtol and all(r <= step_rtol for r in rel.values())
    return {"agree": agree, "steps": len(steps), "first_step_rel": rel[steps[0]] if steps else None,
            "max_rel": rel[worst] if worst is not None else None, "max_rel_step": worst,
            "first_rtol": first_rtol, "step_rtol": step_rtol}


def probe(python: str, timeout_s: float = 60.0) -> dict[str, Any]:
    """torch / CUDA facts as ``python`` sees them ({"cuda": False, "why": ...} when it cannot tell)."""
    try:
        proc = subprocess.run([python, "-c", _PROBE], capture_output=True, text=True, timeout=timeout_s, cwd=ROOT)
    except (subprocess.TimeoutExpired, OSError) as exc:
        return {"cuda": False, "why": f"the torch probe did not answer ({type(exc).__name__})"}
    try:
        return json.loads(proc.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {"cuda": False, "why": f"the torch probe failed: {tail(proc.stderr, 2)}"}


def nvidia_gpus(timeout_s: float = 20.0) -> list[str]:
    """GPU names ``nvidia-smi -L`` lists ([] without nvidia-smi or a driver)."""
    try:
        proc = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired):
        return []
    return [ln.strip() for ln in proc.stdout.splitlines() if ln.startswith("GPU ")] if proc.returncode == 0 else []


def cpu_line(info: dict[str, Any]) -> str:
    why = info.get("why") or (f"torch {info.get('torch')} (CUDA build {info.get('cuda_build')}) sees no CUDA device")
    return f"gpu-check: no CUDA GPU here ({why}); nothing to check"


# ---------------------------------------------------------------------------------------- the check
def _env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "PYTHONUNBUFFERED": "1"}
    env.pop("HYBRIDOCC_TRACEBACK", None)
    return {**env, **(extra or {})}


def make_venv(out: Path, budget: Budget, echo, system_site: bool = True) -> tuple[str, StageResult]:
    """A venv of its own with ``.[cuda,test]`` -> (its python, the stage result); the current interpreter
    when no venv can be made. system_site: reuse this interpreter's packages (its CUDA torch)."""
    venv = out / "venv"
    t0 = time.monotonic()
    py = venv / "bin" / "python"
    made = run_stage([sys.executable, "-m", "venv", *(["--system-site-packages"] if system_site else []), str(venv)],
                     budget.timeout("venv"))
    if made.status != "ok":
        made.detail = f"venv not created ({made.detail}); using {sys.executable}"
        return sys.executable, made
    pip = [str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check", "--retries", "0", "--timeout", "15"]
    full = run_stage(pip + ["-e", f"{ROOT}[cuda,test]"], budget.timeout("venv"))
    res = StageResult(full.status, time.monotonic() - t0, "", {"python": str(py), "extras": "cuda,test"})
    if full.status != "ok":
        echo(f"gpu-check: pip install -e .[cuda,test] did not work ({full.status}); installing hybridocc alone")
        bare = run_stage(pip + ["--no-deps", "--no-build-isolation", "-e", str(ROOT)], budget.timeout("venv"))
        res = StageResult("failed", time.monotonic() - t0,
                          f".[cuda,test] not installed ({full.detail or full.status}); hybridocc alone: {bare.status}",
                          {"python": str(py), "extras": "" if bare.status == "ok" else "none"})
    backend = run_stage([str(py), "-c", "import hybridocc, torch\nfrom hybridocc.ops.sparse_conv import "
                         "sparse_conv_backend_available as f\nprint(f(torch.device('cuda'), torch.float32))"],
                        budget.timeout("probe"), env=_env())
    lines = backend.data.get("output", "").strip().splitlines()
    res.data["sparse_conv_auto"] = lines[-1] if backend.status == "ok" and lines else f"unknown ({backend.detail})"
    """What conv_backend=auto picks for CUDA float32 in the venv: spconv when its CUDA wheel works there."""
    return str(py), res


def train_stage(py: str, data: Path, run: Path, backend: str, budget: Budget) -> StageResult:
    cmd = [py, "-m", "hybridocc", "train", "--preset", "synthetic", "--data", str(data), "--out", str(run), "--force",
           "--no-progress", "--set", f"train.max_steps={TRAIN_STEPS}", "--set", "train.log_every=1",
           "--set", f"runtime.conv_backend={backend}", "--set", "train.val_every=100000",
           "--set", "train.ckpt_every=100000", "--set", "data.num_workers=2", "--set", "train.seed=0",
           "--set", "train.threads=4"]
    res = run_stage(cmd, budget.timeout(f"train_{backend}"), env=_env())
    log = run / "log.jsonl"
    if log.is_file():
        losses = train_losses(log)
        res.data["losses"] = [losses[s] for s in sorted(losses)]
        res.data["steps"] = len(losses)
    if res.status == "ok":
        m = re.search(r"([\d.]+) samples/s", res.data.get("output", ""))
        res.data["samples_per_second"] = float(m.group(1)) if m else None
    return res


def bench_stage(py: str, out: Path, name: str, args: list[str], budget: Budget) -> StageResult:
    path = out / f"{name}.json"
    res = run_stage([py, str(ROOT / "benchmarks" / "bench_model.py"), "--device", "cuda", "--threads", "4",
                     "--json", str(path), *args], budget.timeout(name), env=_env())
    if path.is_file():
        result = json.loads(path.read_text())
        keep = ("forward_s", "step_s", "peak_gpu_gib", "peak_rss_gib", "params", "queries", "components")
        res.data["configs"] = {k: {f: v[f] for f in keep if f in v} for k, v in result.get("configs", {}).items()}
        if result.get("failed"):
            res.data["failed_configs"] = result["failed"]
    return res


def cuda_test_files() -> list[str]:
    """Test files that mention CUDA (their CUDA cases skip without a GPU and run here)."""
    files = []
    for p in sorted((ROOT / "tests").rglob("test_*.py")):
        text = p.read_text(errors="replace")
        if "cuda" in text.lower():
            files.append(str(p.relative_to(ROOT)))
    return files


def pytest_stage(py: str, name: str, paths: list[str], budget: Budget) -> StageResult:
    res = run_stage([py, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o", "addopts=", *paths],
                    budget.timeout(name), env=_env())
    if "output" in res.data:
        res.data["counts"] = pytest_counts(res.data["output"])
        failed = [ln.strip() for ln in res.data["output"].splitlines() if ln.startswith("FAILED ")]
        res.data["failures"] = failed[:20]
    return res


FIXTURES = ROOT / ".." / "shared" / "fixtures"
"""The real-data fixtures bench_model reads (the nuScenes key frame, the Occ3D labels)."""
REQUIRED_STAGES = ("synth", "train_spconv", "train_torch", "bench_fp32", "bench_bf16", "paper_step", "cuda_tests")
"""Stages whose failure or timeout makes the check fail (the venv falls back; the suite may be cut by the
budget: then only its failures count)."""


def check_ok(stages: dict[str, StageResult], train_compare: dict[str, Any]) -> bool:
    """No required stage failed or timed out, the losses agree, and no test of the suite failed."""
    for name in REQUIRED_STAGES:
        if name in stages and stages[name].status in ("failed", "timeout"):
            return False
    suite = stages.get("suite")
    if suite is not None:
        counts = suite.data.get("counts", {})
        if suite.status == "failed" or counts.get("failed", 0) or counts.get("errors", 0):
            return False
    return train_compare.get("agree") is not False


def run_check(out: Path, budget_s: float, use_venv: bool = True, echo=print,
              machine: dict[str, Any] | None = None) -> dict[str, Any]:
    """The CUDA stages (module docstring) -> the report dict (also written by :func:`main`)."""
    budget = Budget(budget_s)
    t_start = time.monotonic()
    out.mkdir(parents=True, exist_ok=True)
    stages: dict[str, StageResult] = {}
    report: dict[str, Any] = {"budget_s": budget_s, "train_steps": TRAIN_STEPS}
    report["probe"] = machine if machine is not None else probe(sys.executable, budget.timeout("probe"))

    def done(name: str, res: StageResult) -> StageResult:
        stages[name] = res
        echo(f"gpu-check: {name}: {res.status} ({res.wall_s:.0f} s){': ' + res.detail if res.detail else ''}")
        return res

    if use_venv:
        py, res = make_venv(out, budget, echo, system_site=bool(report["probe"].get("cuda")))
        done("venv", res)
        if py != sys.executable:
            report["probe"] = probe(py, budget.timeout("probe"))
    else:
        py = sys.executable
        done("venv", StageResult("skipped", 0.0, f"--no-venv: {py}"))

    data = out / "synthetic"
    synth = done("synth", run_stage([py, "-m", "hybridocc", "synth", "--out", str(data), "--num-train",
                                     str(2 * TRAIN_STEPS), "--num-val", "2", "--seed", "0", "--workers", "8"],
                                    budget.timeout("synth"), env=_env()))
    runs = {}
    for backend in ("spconv", "torch"):
        if synth.status != "ok":
            done(f"train_{backend}", StageResult("skipped", 0.0, "no synthetic data"))
            continue
        runs[backend] = done(f"train_{backend}", train_stage(py, data, out / f"train_{backend}", backend, budget))
    losses = {b: r.data.get("losses") for b, r in runs.items() if r.status == "ok" and r.data.get("losses")}
    if len(losses) == 2:
        cmp = compare_losses(dict(enumerate(losses["spconv"], 1)), dict(enumerate(losses["torch"], 1)))
        report["train_compare"] = cmp
        echo(f"gpu-check: spconv vs torch losses: {'agree' if cmp['agree'] else 'DIFFER'} (step 1 rel "
             f"{cmp['first_step_rel']:.2e} <= {FIRST_STEP_RTOL:g}, max rel {cmp['max_rel']:.2e} <= {STEP_RTOL:g})")
    else:
        report["train_compare"] = {"agree": None, "why": "both training runs are needed: "
                                   + ", ".join(f"{b} {r.status}" for b, r in runs.items())}

    benches = {"bench_fp32": ["--only", "hybridocc-resnet", "surroundocc", "--repeats", "3"],
               "bench_bf16": ["--only", "hybridocc-resnet", "surroundocc", "--repeats", "3", "--precision", "bf16"],
               "paper_step": ["--only", "hybridocc-resnet", "--train", "--repeats", "1"]}
    for name, bench_args in benches.items():
        if not FIXTURES.is_dir():
            done(name, StageResult("skipped", 0.0, f"the real-data fixtures are not on this machine ({FIXTURES})"))
        else:
            done(name, bench_stage(py, out, name, bench_args, budget))
    done("cuda_tests", pytest_stage(py, "cuda_tests", cuda_test_files(), budget))
    done("suite", pytest_stage(py, "suite", ["tests"], budget))

    for res in stages.values():
        res.data.pop("output", None)
    report["stages"] = {k: v.to_dict() for k, v in stages.items()}
    report["wall_s"] = round(time.monotonic() - t_start, 1)
    report["ok"] = check_ok(stages, report["train_compare"])
    return report


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "runs" / "gpu_check"), help="work folder (venv, data, runs)")
    ap.add_argument("--json", default=str(result_path("gpu_check")),
                    help="the report (default benchmarks/results/gpu_check.json)")
    ap.add_argument("--budget", type=float, default=DEFAULT_BUDGET_S, help="seconds for the whole check (default 570)")
    ap.add_argument("--no-venv", action="store_true", help="run in this interpreter instead of a venv of its own")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not args.budget > 0:
        print(f"gpu-check: --budget: expected seconds > 0, got {args.budget}", file=sys.stderr)
        return 2
    info = probe(sys.executable)
    gpus = [] if info.get("cuda") else nvidia_gpus()
    if not info.get("cuda") and not gpus:
        print(cpu_line(info))
        return 0
    if gpus:  # a GPU this interpreter's torch does not see: the venv gets its own (CUDA) torch
        print(f"gpu-check: nvidia-smi lists {len(gpus)} GPU(s) but {sys.executable} has no CUDA torch; "
              "installing one into the check's venv")
    out = Path(args.out)
    report = run_check(out, args.budget, use_venv=not args.no_venv, machine=info)
    path = Path(args.json) if args.json else result_path("gpu_check")
    # make gpu-check runs this under the machine's python3, where hybridocc need not be installed: the writer
    # (hybridocc.fileio, standard library only) is imported from this checkout
    sys.path.insert(0, str(ROOT))
    write_result(path, report)
    print(f"gpu-check: {'ok' if report['ok'] else 'PROBLEMS'} in {report['wall_s']:.0f} s; report {path}")
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
