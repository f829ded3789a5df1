"""pcground.runtime: CPU capabilities, ISA limits, usable and free cores, the thread policy."""

import os
import subprocess
import sys
import time

import pytest

from pcground.runtime import CpuInfo, ThreadPolicy, available_cores, cpu_info, free_cores


def test_cpu_info_reads_this_cpu():
    info = cpu_info()
    assert isinstance(info.avx2, bool) and isinstance(info.amx, bool)
    text = info.describe()
    assert (info.model or "unknown CPU") in text
    if info.avx2:
        assert "AVX2" in text


def test_onednn_limit_decides_bf16_and_the_effective_isa():
    amx = CpuInfo("x", avx2=True, avx512=True, avx512_bf16=True, amx=True)
    assert amx.fast_bf16 and amx.effective_isa == "AMX"
    capped = CpuInfo("x", True, True, True, True, onednn_limit="AVX2")
    assert not capped.fast_bf16 and capped.effective_isa == "AVX2"
    assert "ONEDNN_MAX_CPU_ISA=AVX2" in capped.describe()
    bf16 = CpuInfo("x", True, True, True, True, onednn_limit="avx512_core_bf16")
    assert bf16.fast_bf16 and bf16.effective_isa == "AVX-512"
    plain = CpuInfo("x", avx2=True, avx512=False, avx512_bf16=False, amx=False)
    assert not plain.fast_bf16 and plain.effective_isa == "AVX2"


def test_cpu_info_sees_the_environment_limit(monkeypatch):
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "avx2")
    info = cpu_info()
    assert info.onednn_limit == "AVX2" and info.aten_limit == "avx2"
    assert not info.fast_bf16


def test_auto_precision_is_fp32_under_an_avx2_limit(monkeypatch):
    pytest.importorskip("torch")
    from pcground.cnn.inference import resolve_precision

    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    assert resolve_precision("auto", "cpu") == "fp32"
    assert resolve_precision("bf16", "cpu") == "bf16"  # an explicit choice stands


def test_available_cores_is_within_the_machine():
    n = available_cores()
    assert 1 <= n <= (os.cpu_count() or 1)


@pytest.mark.skipif(not os.path.exists("/proc/loadavg"), reason="needs Linux /proc")
def test_free_cores_drops_when_every_core_is_busy():
    n = available_cores()
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        time.sleep(0.5)
        seen = [free_cores() for _ in range(5)]
    finally:
        for p in busy:
            p.kill()
            p.wait()
    assert seen == [1] * 5


def test_thread_policy():
    assert ThreadPolicy(3).next() == 3 and not ThreadPolicy(3).adaptive
    auto = ThreadPolicy(None, max_threads=1)
    assert auto.adaptive and auto.next() == 1
    assert 1 <= ThreadPolicy().next() <= available_cores()
    for bad in (0, -1, 1.5, "2"):
        with pytest.raises(ValueError, match="threads"):
            ThreadPolicy(bad)
