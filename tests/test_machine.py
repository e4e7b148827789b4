"""machine.py: the description every benchmark prints, the GEMM peak, the peak RSS."""

import math
import platform
import subprocess
import sys

import jax

from bodiff_jax import machine


def test_describe_names_the_cpu_the_backend_and_the_jax_version():
    line = machine.describe()
    assert machine.cpu_model() in line
    assert f"jax {jax.__version__} on {jax.default_backend()}" in line
    assert platform.python_version() in line
    assert machine.simd_summary() in line
    assert "\n" not in line  # one line, so it can head a table


def test_simd_summary_lists_present_and_missing_extensions():
    assert machine.simd_summary(frozenset({"fma", "avx2", "sse2"})) == (
        "avx2 fma (no avx512f, avx512_bf16, amx_tile, amx_bf16)")
    assert machine.simd_summary(frozenset(machine.SIMD_FLAGS)) == " ".join(machine.SIMD_FLAGS)
    assert machine.simd_summary(frozenset()) == "flags unknown"


def test_load_average_is_the_one_minute_figure_or_nan(monkeypatch):
    monkeypatch.setattr(machine.os, "getloadavg", lambda: (1.25, 0.5, 0.25))
    assert machine.load_average() == 1.25

    def unavailable():
        raise OSError("no load average on this OS")

    monkeypatch.setattr(machine.os, "getloadavg", unavailable)
    assert math.isnan(machine.load_average())


def test_gemm_peak_is_positive_and_finite():
    gflops = machine.gemm_peak_gflops(n=128, repeats=2)
    assert math.isfinite(gflops) and gflops > 0.0


def test_peak_rss_rises_by_what_a_fresh_process_touches():
    # a fresh interpreter (machine.py imports nothing heavy), so the high-water mark before
    # the allocation is small and the 256 MiB written afterwards must show in it
    code = (
        "import numpy as np; from bodiff_jax import machine; b = machine.peak_rss_mib(); "
        "x = np.ones(256 * 2**20 // 8); print(b, machine.peak_rss_mib())"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    before, after = map(float, out.stdout.split())
    assert 0.0 < before < after
    # 256 MiB written page by page; 8 MiB of slack for pages freed and reused by the allocator
    assert after - before >= 248.0


def test_native_bfloat16_follows_the_platform_and_the_cpu_flags():
    assert machine.native_bfloat16("gpu") and machine.native_bfloat16("tpu")
    assert not machine.native_bfloat16("cpu", frozenset({"avx2", "fma", "avx512f"}))
    assert machine.native_bfloat16("cpu", frozenset({"avx2", "avx512_bf16"}))
    assert machine.native_bfloat16("cpu", frozenset({"amx_bf16", "amx_tile"}))
    assert not machine.native_bfloat16("cpu", frozenset())


def test_cpu_flags_reads_the_flags_line(monkeypatch, tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Test CPU\nflags\t\t: fpu avx2 amx_bf16\n")
    real_open = open
    monkeypatch.setattr("builtins.open", lambda path, *a, **k: real_open(
        info if path == "/proc/cpuinfo" else path, *a, **k))
    assert machine.cpu_flags() == frozenset({"fpu", "avx2", "amx_bf16"})
    assert machine.native_bfloat16("cpu")


class _FakeLibc:
    def __init__(self, result=1):
        self.calls, self.result = [], result

    def mallopt(self, param, value):
        self.calls.append((param, value))
        return self.result


def test_retain_freed_memory_sets_one_arena_no_mmap_no_trim(monkeypatch):
    monkeypatch.delenv(machine.RETAIN_MEMORY_ENV, raising=False)
    monkeypatch.setattr(machine.platform, "system", lambda: "Linux")
    libc = _FakeLibc()
    monkeypatch.setattr(machine, "_retained", False)
    assert machine.retain_freed_memory(libc) is True and machine.freed_memory_retained()
    # glibc's malloc.h: M_ARENA_MAX = -8, M_MMAP_MAX = -4, M_TRIM_THRESHOLD = -1
    assert libc.calls == [(-8, 1), (-4, 0), (-1, 2**31 - 1)]
    monkeypatch.setattr(machine, "_retained", False)
    assert machine.retain_freed_memory(_FakeLibc(result=0)) is False  # mallopt refused
    assert not machine.freed_memory_retained()


def test_retain_freed_memory_opt_out_and_other_systems(monkeypatch):
    libc = _FakeLibc()
    monkeypatch.setenv(machine.RETAIN_MEMORY_ENV, "1")
    assert machine.retain_freed_memory(libc) is False and libc.calls == []
    monkeypatch.delenv(machine.RETAIN_MEMORY_ENV)
    monkeypatch.setattr(machine.platform, "system", lambda: "Darwin")
    assert machine.retain_freed_memory(libc) is False and libc.calls == []
