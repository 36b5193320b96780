"""hybridocc.compat: the torchvision schema shim and the spconv CPU-backward shim, each in a fresh
interpreter (torch library registrations are process-global and must not leak between cases).

Two scripts run in parallel subprocesses:
- ``normal``: the default path (mode 'shim' or 'native'), torchvision + timm import, then the guard:
  with the op already present, a fresh state and extension paths that fail to load must NOT re-declare
  the schemas (a duplicate definition would raise) and must report 'native'.
- ``forced``: extension_paths=[] forces the shim branch where the real extension cannot load; then
  spconv: cuda_available=True leaves spconv untouched, the default patches it and a SubMConv3d forward
  and backward on CPU equal a dense conv3d evaluated at the active sites.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

NORMAL = r"""
import json, os, sys, tempfile
import torch
import hybridocc.compat as compat

out = {}
mode = compat.ensure_torchvision_ops()
out["mode"] = mode
import torchvision, timm
import torchvision.transforms.functional  # noqa: F401  (pulls the meta registrations in)
out["torchvision"] = torchvision.__version__
out["timm"] = timm.__version__
out["cached"] = compat.ensure_torchvision_ops()
out["has_nms"] = compat._has_op("torchvision", "nms")

# guard: op present, fresh state, extensions that fail to load -> no re-declaration, 'native'
keep = dict(compat._TV_STATE)  # keep the shim's Library object alive, as the real state would
compat._TV_STATE.clear()
bad = os.path.join(tempfile.mkdtemp(), "_C.so")
with open(bad, "wb") as fh:
    fh.write(b"not an ELF file")
try:
    out["guard"] = compat.ensure_torchvision_ops(["/nonexistent/_C.so", bad])
except Exception as exc:  # a duplicate registration would land here
    out["guard"] = f"error: {type(exc).__name__}: {exc}"
out["guard_state"] = compat._TV_STATE.get("mode")
print("RESULT " + json.dumps(out))
"""

FORCED = r"""
import ctypes, json
import torch
import hybridocc.compat as compat

out = {}
real = compat._torchvision_extension_paths()
out["real_paths"] = real
try:  # can this machine load the compiled extension at all?
    for p in real:
        ctypes.CDLL(p)
    out["native_loadable"] = bool(real)
except OSError:
    out["native_loadable"] = False
out["mode"] = compat.ensure_torchvision_ops([])
out["again"] = compat.ensure_torchvision_ops([])
import torchvision, timm
import torchvision.transforms.functional  # noqa: F401
out["torchvision_ok"] = True
out["has_nms"] = compat._has_op("torchvision", "nms")

# ---- spconv
import spconv.pytorch.cppcore as cppcore, spconv.pytorch.ops as spops, spconv.pytorch.hash as sphash
mods = [m for m in (cppcore, spops, sphash) if hasattr(m, "get_current_stream")]
orig = [m.get_current_stream for m in mods]
out["n_stream_modules"] = len(mods)
out["cuda_mode"] = compat.patch_spconv(cuda_available=True)
out["untouched"] = all(m.get_current_stream is f for m, f in zip(mods, orig))
compat._SPCONV_STATE.clear()
sp = compat.import_spconv()
out["default_mode"] = compat.patch_spconv()
out["cuda"] = torch.cuda.is_available()
out["patched_all"] = all(m.get_current_stream is compat._null_stream for m in mods)

torch.manual_seed(0)
idx = torch.tensor([[0, 1, 1, 1], [0, 1, 1, 2], [0, 2, 2, 2], [0, 5, 5, 5], [0, 1, 2, 1], [0, 2, 1, 1]], dtype=torch.int32)
feat = torch.randn(6, 4, dtype=torch.float64, requires_grad=True)
conv = sp.SubMConv3d(4, 3, 3, indice_key="k", bias=False).double()
y = conv(sp.SparseConvTensor(feat, idx, [8, 8, 8], 1)).features
g = torch.randn(6, 3, dtype=torch.float64)
(y * g).sum().backward()
# reference: dense conv3d (cross-correlation, padding 1) read at the active sites
i = idx.long()
f2 = feat.detach().clone().requires_grad_(True)
w2 = conv.weight.detach().clone().requires_grad_(True)  # spconv layout (out, k, k, k, in)
dense = torch.zeros(1, 8, 8, 8, 4, dtype=torch.float64).index_put((i[:, 0], i[:, 1], i[:, 2], i[:, 3]), f2)
ref = torch.nn.functional.conv3d(dense.permute(0, 4, 1, 2, 3), w2.permute(0, 4, 1, 2, 3), padding=1)
ref = ref.permute(0, 2, 3, 4, 1)[i[:, 0], i[:, 1], i[:, 2], i[:, 3]]
(ref * g).sum().backward()
out["fwd_err"] = float((ref - y).abs().max())
out["grad_feat_err"] = float((f2.grad - feat.grad).abs().max())
out["grad_w_err"] = float((w2.grad - conv.weight.grad).abs().max())
out["grad_w_norm"] = float(conv.weight.grad.norm())
print("RESULT " + json.dumps(out))
"""


@pytest.fixture(scope="module")
def results() -> dict:
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    procs = {
        name: subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], cwd=REPO, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for name, code in (("normal", NORMAL), ("forced", FORCED))
    }
    out = {}
    for name, p in procs.items():
        stdout, stderr = p.communicate(timeout=120)
        lines = [ln for ln in stdout.splitlines() if ln.startswith("RESULT ")]
        assert p.returncode == 0 and lines, f"{name} subprocess failed (rc {p.returncode}):\n{stdout}\n{stderr[-3000:]}"
        out[name] = json.loads(lines[-1][len("RESULT "):])
    return out


def test_default_path_mode_and_imports(results: dict) -> None:
    r = results["normal"]
    assert r["mode"] in ("shim", "native")
    assert r["cached"] == r["mode"]  # idempotent: the state is cached
    assert r["torchvision"] and r["timm"]
    assert r["has_nms"]  # the schema exists either way (native kernel or shim declaration)


def test_guard_does_not_redeclare_an_existing_op(results: dict) -> None:
    r = results["normal"]
    assert r["guard"] == "native", r["guard"]
    assert r["guard_state"] == "native"


def test_forced_shim_branch_then_torchvision_imports(results: dict) -> None:
    r = results["forced"]
    if r["native_loadable"]:
        # the compiled extension registered its ops when loaded: the guard must see them
        assert r["mode"] == "native"
    else:
        assert r["mode"] == "shim"
    assert r["again"] == r["mode"]
    assert r["torchvision_ok"] and r["has_nms"]


def test_spconv_native_with_cuda_untouched(results: dict) -> None:
    r = results["forced"]
    assert r["n_stream_modules"] == 3  # cppcore, ops, hash bind get_current_stream by name
    assert r["cuda_mode"] == "native"
    assert r["untouched"]


def test_spconv_patched_on_cpu_and_submconv_backward_matches_dense(results: dict) -> None:
    r = results["forced"]
    if r["cuda"]:  # with CUDA nothing is patched, and the backward works natively
        assert r["default_mode"] == "native" and not r["patched_all"]
    else:
        assert r["default_mode"] == "patched" and r["patched_all"]
    assert r["fwd_err"] < 1e-12 and r["grad_feat_err"] < 1e-12 and r["grad_w_err"] < 1e-12
    assert r["grad_w_norm"] > 0
