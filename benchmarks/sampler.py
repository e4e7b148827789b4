"""Whole-sequence sampling speed: frames/s, compile time and peak memory of `sample_sequence`.

    python benchmarks/sampler.py                      # T = 400, 1600, 6400; 50 steps, stride 20
    python benchmarks/sampler.py --sizes 400 --repeats 3
    python benchmarks/sampler.py --quick              # T = 100 and 400, 10 steps, 2 repeats
    python benchmarks/sampler.py --sizes 216000 --steps 2 --repeats 1   # one hour at 60 fps

The official-size DiT (21.9 M parameters, random init) runs the "official" sampler (steps=50:
49 reverse steps, per-step window fusion). Each T runs in its own subprocess; "peak RSS" is
the high-water mark of the sampling phase alone (VmHWM reset after the model is built; falls
back to ru_maxrss of the whole process where /proc is missing) and "RSS before" the resident
memory just before sampling. Frames/s come from the min and median of --repeats runs after a
first (compiling) call; "compile s" is that first call minus the fastest run. On a shared
machine, "fps (CPU time)" = T x CPUs / process CPU seconds estimates the frames/s with every
CPU to itself (meaningful on the CPU backend only, where XLA's threads do all the work; an
estimate, since contention also costs cache). The machine and a float32 GEMM peak measured
in the same run are printed with them. Runs unchanged on a GPU (peak memory is then host
RSS; the device's own peak is printed where it reports one).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import jax

    devs = ", ".join(sorted({d.device_kind for d in jax.devices()}))
    return (
        f"{platform.system()} {platform.machine()}, {cpu}, {os.cpu_count()} CPUs visible, "
        f"jax {jax.__version__} on {jax.default_backend()} ({devs}), "
        f"load average {os.getloadavg()[0]:.1f}"
    )


def gemm_peak(n: int = 1536, repeats: int = 5) -> float:
    """float32 GFLOP/s of an n x n x n jitted matmul, best of `repeats`."""
    import jax
    import jax.numpy as jnp

    a = jnp.ones((n, n), jnp.float32) * 0.5
    f = jax.jit(lambda x, y: x @ y)
    f(a, a).block_until_ready()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        f(a, a).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def rss_mib() -> float:
    """Peak resident memory of this process in MiB: VmHWM (resettable), else ru_maxrss."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def current_rss_mib() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (Linux clear_refs "5"), so that the peak measured
    afterwards is the sampler's and not the model initialisation's."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def child(args) -> dict:
    """One T: build the model, compile, run; returns a dict of figures."""
    import jax
    import numpy as np

    from bodiff_jax import inference, models
    from bodiff_jax.diffusion import sampler as SM

    config = models.DiTConfig.official() if args.model == "official" else models.DiTConfig.tiny()
    t0 = time.perf_counter()
    params = jax.jit(models.init_params, static_argnums=1)(jax.random.key(0), config)
    jax.block_until_ready(params)
    init_s = time.perf_counter() - t0
    peak_reset = reset_peak_rss()
    rss_model = current_rss_mib()  # params + runtime, before sampling
    T = args.T
    sparse = np.random.default_rng(0).standard_normal((T, config.cond_dim)).astype(np.float32) * 0.3
    kw = {
        "steps": args.steps,
        "stride": args.stride,
        "sampler": args.sampler,
        "window_chunk": args.window_chunk,
    }
    plan = SM.plan_windows(T, config.window, args.stride, window_chunk=args.window_chunk)

    t0 = time.perf_counter()
    out = inference.sample_sequence(params, config, sparse, jax.random.key(1), **kw)
    out.block_until_ready()
    first_s = time.perf_counter() - t0
    times, cpu = [], []
    for r in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = inference.sample_sequence(params, config, sparse, jax.random.key(2 + r), **kw)
        out.block_until_ready()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    assert np.all(np.isfinite(np.asarray(out))), "non-finite sample"
    n_rev = SM.num_reverse_steps(args.sampler, args.steps)
    best, med = min(times), statistics.median(times)
    res = {
        "T": T,
        "windows": plan.num_windows,
        "padded_windows": plan.padded_windows,
        "chunk": plan.chunk,
        "reverse_steps": n_rev,
        "init_s": init_s,
        "compile_s": first_s - best,  # first call minus a warm call: trace + compile
        "min_s": best,
        "median_s": med,
        "fps_max": T / best,
        "fps_median": T / med,
        "cpu_s_min": min(cpu),
        # On a shared machine: frames/s if this process had every CPU to itself.
        "fps_cpu_time": T * (os.cpu_count() or 1) / min(cpu),
        "ms_per_window_forward": 1e3 * best / (n_rev * plan.padded_windows),
        "rss_model_mib": rss_model,
        "peak_rss_mib": rss_mib(),
        "peak_is_sampling_only": peak_reset,
        "traces": inference.TRACE_COUNTS["sample"],
    }
    stats = getattr(jax.devices()[0], "memory_stats", lambda: None)() or {}  # None on CPU
    if "peak_bytes_in_use" in stats:
        res["device_peak_mib"] = stats["peak_bytes_in_use"] / 2**20
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=None, help="sequence lengths T")
    p.add_argument("--steps", type=int, default=None, help="respaced steps (default 50)")
    p.add_argument("--stride", type=int, default=20)
    p.add_argument("--sampler", default="official", choices=["official", "ddim", "ddpm"])
    p.add_argument("--repeats", type=int, default=None, help="timed runs per T (default 3)")
    p.add_argument("--window-chunk", type=int, default=None, help="windows per network call")
    p.add_argument("--model", default="official", choices=["official", "tiny"])
    p.add_argument("--quick", action="store_true", help="T = 100, 400; 10 steps; 2 repeats")
    p.add_argument(
        "--in-process", action="store_true", help="no subprocess per T (shared peak RSS)"
    )
    p.add_argument("--T", type=int, default=None, help=argparse.SUPPRESS)  # child mode
    p.add_argument("--json", action="store_true", help="print one JSON line per T")
    args = p.parse_args(argv)
    args.sizes = args.sizes or ([100, 400] if args.quick else [400, 1600, 6400])
    args.steps = args.steps or (10 if args.quick else 50)
    args.repeats = args.repeats or (2 if args.quick else 3)

    if args.T is not None:  # child
        print("RESULT " + json.dumps(child(args)), flush=True)
        return 0

    print(f"machine: {machine()}")
    print(f"float32 GEMM peak (1536^3 matmul): {gemm_peak():.0f} GFLOP/s")
    print(
        f"model {args.model}, sampler {args.sampler}, steps {args.steps}, stride {args.stride}, "
        f"window_chunk {args.window_chunk or 'default'}, {args.repeats} timed runs per T"
    )
    header = (
        f"{'T':>7} {'win':>5} {'pad':>5} {'steps':>5} {'frames/s max':>12} {'median':>8} "
        f"{'min s':>8} {'compile s':>9} {'ms/win-fwd':>10} {'peak RSS MiB':>12} "
        f"{'RSS before':>10} {'fps (CPU time)':>14}"
    )
    print(header)
    results = []
    for T in args.sizes:
        cmd = [
            sys.executable,
            os.path.abspath(__file__),
            "--T",
            str(T),
            "--steps",
            str(args.steps),
            "--stride",
            str(args.stride),
            "--sampler",
            args.sampler,
            "--repeats",
            str(args.repeats),
            "--model",
            args.model,
        ]
        if args.window_chunk:
            cmd += ["--window-chunk", str(args.window_chunk)]
        if args.in_process:
            a = argparse.Namespace(**{**vars(args), "T": T})
            r = child(a)
        else:
            proc = subprocess.run(cmd, check=False, capture_output=True, text=True)
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
            if proc.returncode or not lines:
                print(f"T={T}: failed (rc {proc.returncode})\n{proc.stderr[-2000:]}")
                continue
            r = json.loads(lines[-1][len("RESULT ") :])
        results.append(r)
        extra = f"  device peak {r['device_peak_mib']:.0f} MiB" if "device_peak_mib" in r else ""
        print(
            f"{r['T']:>7} {r['windows']:>5} {r['padded_windows']:>5} {r['reverse_steps']:>5} "
            f"{r['fps_max']:>12.1f} {r['fps_median']:>8.1f} {r['min_s']:>8.2f} "
            f"{r['compile_s']:>9.1f} {r['ms_per_window_forward']:>10.2f} "
            f"{r['peak_rss_mib']:>12.0f} {r['rss_model_mib']:>10.0f} "
            f"{r['fps_cpu_time']:>14.1f}{extra}",
            flush=True,
        )
        if args.json:
            print(json.dumps(r))
    return 0 if results else 1


if __name__ == "__main__":
    sys.exit(main())
