"""hybridocc.ops.precision: the native-bf16 probe and the warning for train.bf16 / eval.bf16 where it is slow."""

import warnings

import pytest
import torch

from hybridocc.ops import precision
from hybridocc.ops import sparse_conv as sc


def test_probe_is_boolean_and_float32_is_always_native():
    assert isinstance(precision.native_reduced_precision(torch.bfloat16, "cpu"), bool)
    assert precision.native_reduced_precision(torch.float32, "cpu") is True


@pytest.mark.parametrize("native", [True, False])
def test_warns_once_naming_the_setting_only_without_native_bf16(monkeypatch, native):
    monkeypatch.setattr(precision, "_cpu_native", lambda dtype: native or dtype == torch.float32)
    monkeypatch.setattr(precision, "_WARNED", set())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        first = precision.warn_if_slow_bf16("train.bf16", "cpu")
        second = precision.warn_if_slow_bf16("train.bf16", torch.device("cpu"))
        off = precision.warn_if_slow_bf16("eval.bf16", "cpu", enabled=False)
    assert off is None
    if native:
        assert first is None and second is None and not caught
        return
    assert first == second and "train.bf16=true" in first and "train.bf16=false" in first
    assert "no native bfloat16" in first
    msgs = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert msgs == [first]  # once per process and setting
    # another setting warns on its own
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        other = precision.warn_if_slow_bf16("eval.bf16", "cpu")
    assert "eval.bf16=true" in other and [str(w.message) for w in caught] == [other]
    flag = precision.warn_if_slow_bf16("--precision bf16", "cpu", instead="--precision fp32")
    assert flag.startswith("--precision bf16: ") and "use --precision fp32 for float32" in flag


def test_sparse_conv_gemm_dtype_follows_the_probe(monkeypatch):
    cpu = torch.device("cpu")
    monkeypatch.setattr(precision, "_cpu_native", lambda dtype: False)
    assert sc._gemm_dtype(torch.bfloat16, cpu) == torch.float32
    monkeypatch.setattr(precision, "_cpu_native", lambda dtype: True)
    assert sc._gemm_dtype(torch.bfloat16, cpu) == torch.bfloat16


def test_machine_info_reads_the_cpu_model_and_the_isa_flags(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nmodel name\t: Test CPU 9000\nflags\t\t: fpu sse avx2 fma avx512f avx512_bf16\n\n"
                       "processor\t: 1\nmodel name\t: Test CPU 9000\nflags\t\t: fpu sse avx2 fma avx512f avx512_bf16\n")
    info = precision.machine_info(cpuinfo)
    assert info["cpu"] == "Test CPU 9000"
    assert info["isa"] == ["avx2", "fma", "avx512f", "avx512_bf16"]
    assert info["bf16_native"] == precision.native_reduced_precision(torch.bfloat16, "cpu")
    assert info["torch"] == torch.__version__ and info["logical_cpus"] >= 1
    line = precision.describe_machine(info)
    assert "Test CPU 9000" in line and "no AVX-512" not in line
    avx2 = precision.describe_machine({**info, "isa": ["avx2", "fma"], "bf16_native": False})
    assert "no AVX-512" in avx2 and "native bf16: no" in avx2
    # no cpuinfo (not Linux): still a dict, the ISA unknown
    missing = precision.machine_info(tmp_path / "absent")
    assert missing["isa"] == [] and "ISA unknown" in precision.describe_machine(missing)
