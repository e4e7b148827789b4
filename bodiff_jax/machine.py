"""The machine a figure was measured on: CPU, cores, load, backend, and a GEMM peak.

Benchmarks and experiment reports print :func:`describe` (and, where a percentage of peak is
quoted, :func:`gemm_peak_gflops` measured in the same run), so every timing carries its
machine.
"""

from __future__ import annotations

import math
import os
import platform
import time

__all__ = [
    "BF16_CPU_FLAGS", "SIMD_FLAGS", "cpu_flags", "cpu_model", "current_rss_mib", "describe",
    "freed_memory_retained", "gemm_peak_gflops", "load_average", "native_bfloat16",
    "peak_rss_mib", "reset_peak_rss", "retain_freed_memory", "simd_summary",
]

# CPU flags (/proc/cpuinfo) of bfloat16 dot-product instructions: AVX512-BF16 (Zen 4, Cooper
# Lake and later Xeons) and AMX-BF16 (Sapphire Rapids and later). Without them XLA emulates a
# bfloat16 dot in float32 and mixed precision is slower than float32 (benchmarks/README.md).
BF16_CPU_FLAGS = ("avx512_bf16", "amx_bf16")


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo, else what ``platform`` reports."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def native_bfloat16(platform_name: str, flags: frozenset[str] | None = None) -> bool:
    """Whether bfloat16 GEMMs run natively on a JAX platform ("cpu", "gpu", "cuda", "rocm",
    "tpu"): always on accelerators; on a CPU when it has one of `BF16_CPU_FLAGS` (`flags`
    default: this machine's `cpu_flags()`)."""
    if platform_name != "cpu":
        return True
    flags = cpu_flags() if flags is None else flags
    return any(flag in flags for flag in BF16_CPU_FLAGS)


def load_average() -> float:
    """The 1-minute load average (NaN where the OS has none)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


# The vector / matrix extensions that decide the CPU's GEMM speed, as /proc/cpuinfo names them.
SIMD_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16")


def simd_summary(flags: frozenset[str] | None = None) -> str:
    """The `SIMD_FLAGS` this CPU has, e.g. "avx2 fma (no avx512f, avx512_bf16, amx_tile,
    amx_bf16)"; "flags unknown" where /proc/cpuinfo is missing."""
    flags = cpu_flags() if flags is None else flags
    if not flags:
        return "flags unknown"
    have = [f for f in SIMD_FLAGS if f in flags]
    lack = [f for f in SIMD_FLAGS if f not in flags]
    return " ".join(have) + (f" (no {', '.join(lack)})" if lack else "")


def describe() -> str:
    """One line: OS, CPU and its SIMD flags, visible cores, load, JAX version, backend and
    devices, and whether `retain_freed_memory` applied."""
    import jax

    devices = jax.devices()
    kinds = ", ".join(sorted({getattr(d, "device_kind", d.platform) for d in devices}))
    return (
        f"{platform.system()} {platform.machine()}, {cpu_model()} [{simd_summary()}], "
        f"{os.cpu_count()} CPUs "
        f"visible, load average {load_average():.1f}; jax {jax.__version__} on "
        f"{jax.default_backend()} ({len(devices)} x {kinds}); Python {platform.python_version()}"
        f"; malloc {'freed memory retained' if _retained else 'glibc defaults'}"
    )


def gemm_peak_gflops(n: int = 1536, repeats: int = 5, dtype: str = "float32") -> float:
    """GFLOP/s of a jitted ``n x n @ n x n`` matmul on the default device, best of ``repeats``."""
    import jax
    import jax.numpy as jnp

    a = jnp.full((n, n), 0.5, dtype)
    matmul = jax.jit(lambda x, y: x @ y)
    matmul(a, a).block_until_ready()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        matmul(a, a).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def _status_mib(field: str) -> float:
    """A memory field of /proc/self/status ("VmRSS", "VmHWM") in MiB; NaN where absent."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def current_rss_mib() -> float:
    """This process's resident memory now, in MiB (VmRSS; NaN off Linux)."""
    return _status_mib("VmRSS")


def peak_rss_mib() -> float:
    """This process's peak resident memory in MiB (VmHWM, else ``ru_maxrss``)."""
    peak = _status_mib("VmHWM")
    if not math.isnan(peak):
        return peak
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (Linux clear_refs "5"), so that a peak read afterwards
    is that of what ran since; False where the OS does not allow it."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


# glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -4, -8
RETAIN_MEMORY_ENV = "BODIFF_MALLOC_DEFAULTS"  # set to 1: leave glibc's allocator as it is
_retained = False  # whether retain_freed_memory() applied its settings in this process


def freed_memory_retained() -> bool:
    """Whether `retain_freed_memory` applied its settings in this process (runs report it)."""
    return _retained


def retain_freed_memory(libc=None) -> bool:
    """Make glibc's malloc keep freed memory for re-use (Linux; a no-op elsewhere, or when
    the environment sets BODIFF_MALLOC_DEFAULTS=1). True when applied.

    XLA on CPU allocates a training step's temporaries afresh each step; under glibc's
    defaults (an arena per thread, large blocks mmapped, freed memory trimmed) every step then
    touches fresh pages. This sets one arena, no mmap and no trimming (the measured gain:
    docs/design_notes.md). It must run before JAX starts its threads (before the
    first computation): threads keep the arena they were given. The cost: the process keeps
    its peak heap instead of returning it to the OS. `bodiff` calls it at start-up."""
    if os.environ.get(RETAIN_MEMORY_ENV, "") == "1" or platform.system() != "Linux":
        return False
    try:
        if libc is None:
            import ctypes

            libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl)
        return False
    global _retained
    applied = all(mallopt(param, value) == 1 for param, value in (
        (_M_ARENA_MAX, 1), (_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, 2**31 - 1)))
    _retained = _retained or applied
    return applied
