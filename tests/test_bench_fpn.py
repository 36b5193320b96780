"""benchmarks/bench_fpn.py runs on small inputs and times the two presets' FPNs."""

from __future__ import annotations

from tests.helpers.bench_scripts import load_benchmark


def test_bench_fpn_times_both_presets_on_small_features(capsys):
    mod = load_benchmark("bench_fpn")
    fpns, chans, strides = mod.build_fpns()
    assert set(fpns) == {"nuscenes", "surroundocc"} and strides == [8, 16, 32]
    assert fpns["nuscenes"].out_channels == 256 and fpns["surroundocc"].out_channels == 512
    assert mod.main(["--hw", "64", "128", "--cams", "1", "--repeats", "1", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert "FPN of preset nuscenes" in out and "surroundocc - nuscenes" in out
