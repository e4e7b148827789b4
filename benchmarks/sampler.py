"""Whole-sequence sampling speed: frames/s, compile time and peak memory of `sample_sequence`,
with the official PyTorch loop side by side.

    python benchmarks/sampler.py                      # T = 400, 1600, 6400; 50 steps, stride 20
    python benchmarks/sampler.py --sizes 400 --rounds 3 --impls fast reference torch
    python benchmarks/sampler.py --quick              # T = 100 and 400, 10 steps, 2 repeats
    python benchmarks/sampler.py --hour               # T = 216,000 (one hour at 60 fps), 2 steps
    python benchmarks/sampler.py --hour --steps 50    # the whole 50-step hour (~50 min here)
    python benchmarks/sampler.py --compile-check      # compile time vs steps; bucket re-use

The official-size DiT (21.9 M parameters, random init) runs the "official" sampler (steps=50:
49 reverse steps, per-step window fusion). Implementations (--impls):
  fast         sample_sequence on the fast DiT path (float32): weights folded once, the
               condition term once per sequence, adaLN modulations once per step
  fast-bf16    the same with bfloat16 GEMM operands (compute_dtype="bfloat16"); its sample
               is compared with the float32 one from the same noise (max |diff| and the mean
               joint-rotation angle between them)
  reference    sample_sequence(fast=False): `models.denoise` on every call
  torch        benchmarks/torch_sampler_reference.py: the official per-step loop in PyTorch
               with the official dense (windows x T) fusion, same windows and work
  torch-index_add  the same loop with an O(T) index_add_ fusion
  torch-1thr   "torch" with one intra-op thread (on a loaded machine OpenMP's spinning
               barriers make torch's default 2 threads several times slower than 1)
Each (implementation, T) runs in its own subprocess, --rounds times, the implementations taking
turns (A/B interleaved, so that a busy machine slows all alike); min and median are over every
timed run of every round. "peak RSS" is the high-water mark of
the sampling phase alone (VmHWM reset after the model is built; ru_maxrss of the whole process
where /proc is missing), "RSS before" the resident memory just before sampling. Frames/s are
T / time from the min and median of --repeats runs after a first (compiling) call; "compile
s" is JAX's trace + lowering + XLA compile time (jax.monitoring events) of that first call
(torch: first call minus the fastest run). On a shared machine, "fps (CPU time)" = T x
CPUs / process CPU seconds estimates the frames/s with every CPU to itself (CPU backend only;
an upper bound on the work, since spinning threads count). "vs torch" = torch's min time /
this row's min time at the same T. The machine, load and a float32 GEMM peak measured in the
same run are printed. Runs unchanged on a GPU (peak memory is then host RSS; the device's
own peak is printed where it reports one).

--hour samples T = 216,000 frames (10,799 windows in chunks of --window-chunk) with --steps
2 by default (1 reverse step: the memory and the per-step time are those of the 50-step run,
which would take 49 times as long); it prints the measured time and the 49-step estimate.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from bodiff_jax.machine import (
    current_rss_mib,
    describe,
    gemm_peak_gflops,
    load_average,
    peak_rss_mib,
    reset_peak_rss,
    retain_freed_memory,
)

HERE = Path(__file__).resolve().parent
JAX_IMPLS = ("fast", "fast-bf16", "reference")
TORCH_IMPLS = ("torch", "torch-index_add", "torch-1thr")
HOUR_FRAMES = 216_000


def _inputs(T: int, cond_dim: int = 54, joints: int = 22, feats: int = 6):
    import numpy as np

    rng = np.random.default_rng(0)
    sparse = rng.standard_normal((T, cond_dim)).astype(np.float32) * 0.3
    noise = rng.standard_normal((T, joints, feats)).astype(np.float32)
    return sparse, noise


_COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)
_COMPILE_SECONDS = [0.0]


def _install_compile_clock() -> None:
    """Sum JAX's trace + lowering + XLA compile durations (jax.monitoring events) into
    _COMPILE_SECONDS: compile time that the load on a shared machine does not blur."""
    import jax

    def listener(name, duration, **_):
        if name in _COMPILE_EVENTS:
            _COMPILE_SECONDS[0] += duration

    jax.monitoring.register_event_duration_secs_listener(listener)


def _timed(run, repeats: int):
    """(first call s, [wall s], [cpu s]) of run(r) for r = 0 (compiling) .. repeats.

    repeats = 0 (runs too long to repeat, e.g. the 50-step hour): the first call is the timed
    one, less the compile seconds the jax.monitoring clock counted inside it."""
    _COMPILE_SECONDS[0] = 0.0
    t0, c0 = time.perf_counter(), time.process_time()
    run(0)
    first = time.perf_counter() - t0
    if repeats == 0:
        compile_s = _COMPILE_SECONDS[0]
        return first, [first - compile_s], [time.process_time() - c0 - compile_s]
    times, cpu = [], []
    for r in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        run(r + 1)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return first, times, cpu


def _mean_angle_deg(a, b) -> float:
    """Mean geodesic angle (degrees) between the rotations of two (T, 22, 6) samples."""
    import numpy as np

    from bodiff_jax.geometry import rotations

    ra = rotations.sixd_to_matrix(np.asarray(a))
    rb = rotations.sixd_to_matrix(np.asarray(b))
    return float(np.degrees(np.mean(np.asarray(rotations.geodesic_angle(ra, rb)))))


def child_jax(args) -> dict:
    """One (JAX implementation, T): build the model, compile, run; a dict of figures."""
    import jax
    import numpy as np

    from bodiff_jax.inference import sequence as inference, window_plan
    from bodiff_jax import models
    from bodiff_jax.diffusion import sampler as SM

    config = models.DiTConfig.official() if args.model == "official" else models.DiTConfig.tiny()
    t0 = time.perf_counter()
    params = jax.jit(models.init_params, static_argnums=1)(jax.random.key(0), config)
    jax.block_until_ready(params)
    init_s = time.perf_counter() - t0
    peak_reset = reset_peak_rss()
    rss_model = current_rss_mib()  # params + runtime, before sampling
    T = args.T
    sparse, noise = _inputs(T, config.cond_dim)
    impl_kw = {
        "fast": {},
        "fast-bf16": {"compute_dtype": "bfloat16"},
        "reference": {"fast": False},
    }[args.child]
    kw = {
        "steps": args.steps,
        "stride": args.stride,
        "sampler": args.sampler,
        "window_chunk": args.window_chunk,
        **impl_kw,
    }
    plan = window_plan.plan_windows(T, config.window, args.stride, window_chunk=args.window_chunk)
    holder = {}
    _install_compile_clock()

    def run(r):
        init = noise if r == 0 else None  # the first call from the shared noise (accuracy)
        out = inference.sample_sequence(
            params, config, sparse, jax.random.key(1 + r), init_noise=init, **kw
        )
        out.block_until_ready()
        holder.setdefault("first", out)

    first_s, times, cpu = _timed(run, args.repeats)
    compile_s = _COMPILE_SECONDS[0]  # every compile so far happened in the first call
    peak = peak_rss_mib()
    out = np.asarray(holder["first"])
    assert np.all(np.isfinite(out)), "non-finite sample"
    traces = inference.compiled_count()
    n_rev = SM.num_reverse_steps(args.sampler, args.steps)
    best, med = min(times), statistics.median(times)
    res = {
        "impl": args.child,
        "T": T,
        "windows": plan.num_windows,
        "padded_windows": plan.padded_windows,
        "chunk": plan.chunk,
        "reverse_steps": n_rev,
        "init_s": init_s,
        "compile_s": compile_s,  # trace + lowering + XLA compile of the first call
        "first_call_s": first_s,
        "times": times,
        "min_s": best,
        "median_s": med,
        "fps_max": T / best,
        "fps_median": T / med,
        "cpu_s_min": min(cpu),
        "fps_cpu_time": T * (os.cpu_count() or 1) / min(cpu),
        "ms_per_window_forward": 1e3 * best / (n_rev * plan.padded_windows),
        "rss_model_mib": rss_model,
        "peak_rss_mib": peak,
        "peak_is_sampling_only": peak_reset,
        "load": load_average(),
    }
    # Another length of the same window bucket must reuse the program (no new trace).
    same_bucket = [
        t2
        for t2 in range(T - 1, max(T - 20, 0), -1)
        if window_plan.plan_windows(t2, config.window, args.stride).padded_windows == plan.padded_windows
    ]
    if same_bucket and not args.no_bucket_check:
        t2 = same_bucket[0]  # with the same kind of init as the first call (given noise)
        inference.sample_sequence(
            params, config, sparse[:t2], jax.random.key(9), init_noise=noise[:t2], **kw
        ).block_until_ready()
        res["bucket_check_T"] = same_bucket[0]
        res["recompiled_in_bucket"] = inference.compiled_count() != traces
    if args.child == "fast-bf16" and T <= args.accuracy_max_T:
        f32 = inference.sample_sequence(
            params, config, sparse, jax.random.key(1), init_noise=noise,
            **{k: v for k, v in kw.items() if k != "compute_dtype"},
        )  # fmt: skip
        res["bf16_vs_f32_max_abs"] = float(np.abs(out - np.asarray(f32)).max())
        res["bf16_vs_f32_mean_deg"] = _mean_angle_deg(out, f32)
    if args.child == "fast" and not args.no_post:
        # what `bodiff sample` adds for a model trained here: the 1-frame smoothing and the
        # tracker fit (bodiff_jax.inference.smoothing, bodiff_jax.inference.tracker_fit), on this sample
        from bodiff_jax.inference.smoothing import smooth_rotations
        from bodiff_jax.inference.tracker_fit import fit_to_trackers

        sparse_j = jax.numpy.asarray(sparse)

        def post(r):
            fit_to_trackers(smooth_rotations(out, 1.0), sparse_j, None).block_until_ready()

        _, post_times, _ = _timed(post, max(args.repeats, 1))
        res["post_s"] = min(post_times)
        res["post_ms_per_frame"] = 1e3 * min(post_times) / T
    stats = getattr(jax.devices()[0], "memory_stats", lambda: None)() or {}  # None on CPU
    if "peak_bytes_in_use" in stats:
        res["device_peak_mib"] = stats["peak_bytes_in_use"] / 2**20
    return res


def child_torch(args) -> dict:
    """One (torch implementation, T): the official loop, timed; a dict of figures."""
    import torch

    sys.path.insert(0, str(HERE))
    import torch_sampler_reference as ts

    if args.child == "torch-1thr":
        torch.set_num_threads(1)
    elif args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    model = ts.official_model().to(device)
    peak_reset = reset_peak_rss()
    rss_model = current_rss_mib()
    T = args.T
    sparse, noise = _inputs(T)
    sparse_t, noise_t = torch.from_numpy(sparse).to(device), torch.from_numpy(noise).to(device)
    fusion = "index_add" if args.child == "torch-index_add" else "dense"
    chunk = args.window_chunk or 256

    def run(r):
        ts.sample_official(
            model, sparse_t, noise_t, steps=args.steps, stride=args.stride, chunk=chunk,
            fusion=fusion,
        ).cpu()  # fmt: skip  (.cpu(): waits for a GPU to finish)

    first_s, times, cpu = _timed(run, args.torch_repeats)
    n = len(ts.window_starts(T, 41, args.stride))
    n_rev = (999 * args.steps) // 1000
    best = min(times)
    return {
        "impl": args.child,
        "T": T,
        "windows": n,
        "padded_windows": n,
        "chunk": chunk,
        "reverse_steps": n_rev,
        "compile_s": max(first_s - best, 0.0),  # torch: first-call (warm-up) overhead
        "first_call_s": first_s,
        "times": times,
        "min_s": best,
        "median_s": statistics.median(times),
        "fps_max": T / best,
        "fps_median": T / statistics.median(times),
        "cpu_s_min": min(cpu),
        "fps_cpu_time": T * (os.cpu_count() or 1) / min(cpu),
        "ms_per_window_forward": 1e3 * best / (n_rev * n),
        "rss_model_mib": rss_model,
        "peak_rss_mib": peak_rss_mib(),
        "peak_is_sampling_only": peak_reset,
        "threads": torch.get_num_threads(),
        "load": load_average(),
    }


def compile_check(args) -> None:
    """Compile time of the T = 400 program at several step counts (the scan over steps makes
    it independent of the count), and trace counts across lengths of one bucket."""
    import jax

    from bodiff_jax.inference import sequence as inference
    from bodiff_jax import models

    config = models.DiTConfig.official()
    params = jax.jit(models.init_params, static_argnums=1)(jax.random.key(0), config)
    sparse, _ = _inputs(400)
    _install_compile_clock()
    for impl, kw in (
        ("fast", {}), ("fast-bf16", {"compute_dtype": "bfloat16"}), ("reference", {"fast": False})
    ):  # fmt: skip
        for steps in (10, 50):
            _COMPILE_SECONDS[0] = 0.0
            t0 = time.perf_counter()
            inference.sample_sequence(
                params, config, sparse, jax.random.key(0), steps=steps, **kw
            ).block_until_ready()
            first = time.perf_counter() - t0
            print(
                f"  {impl:9s} T=400 steps {steps:2d}: compile {_COMPILE_SECONDS[0]:4.1f} s "
                f"(trace + lower + XLA), first call {first:5.1f} s; load {load_average():.1f}",
                flush=True,
            )
    before = inference.compiled_count()
    lengths = (381, 390, 400)  # 19 windows each: one 20-window bucket
    for T in lengths:
        inference.sample_sequence(
            params, config, sparse[:T], jax.random.key(2), steps=10
        ).block_until_ready()
    print(f"  lengths {lengths} (one bucket): {inference.compiled_count() - before} compile(s)")


def _merge(rows: list[dict]) -> dict:
    """One implementation's rounds at one T -> one row: min / median over every timed run,
    the largest peak RSS, the median compile time, the mean load."""
    out = dict(rows[0])
    times = [t for r in rows for t in r["times"]]
    best, med = min(times), statistics.median(times)
    T = out["T"]
    out.update(
        min_s=best, median_s=med, fps_max=T / best, fps_median=T / med,
        cpu_s_min=min(r["cpu_s_min"] for r in rows),
        fps_cpu_time=max(r["fps_cpu_time"] for r in rows),
        ms_per_window_forward=1e3 * best / (out["reverse_steps"] * out["padded_windows"]),
        peak_rss_mib=max(r["peak_rss_mib"] for r in rows),
        rss_model_mib=min(r["rss_model_mib"] for r in rows),
        compile_s=statistics.median(r["compile_s"] for r in rows),
        load=statistics.fmean(r["load"] for r in rows), rounds=len(rows), times=times,
    )  # fmt: skip
    if any(r.get("recompiled_in_bucket") for r in rows):
        out["recompiled_in_bucket"] = True
    return out


def _run_child(args, impl: str, T: int, steps: int, *, checks: bool = True) -> dict | None:
    """Run one (implementation, T) child; checks=False skips its bucket / bf16 checks."""
    cmd = [
        sys.executable, os.path.abspath(__file__), "--child", impl, "--T", str(T),
        "--steps", str(steps), "--stride", str(args.stride), "--sampler", args.sampler,
        "--repeats", str(args.repeats), "--torch-repeats", str(args.torch_repeats),
        "--model", args.model,
        "--accuracy-max-T", str(args.accuracy_max_T if checks else 0),
    ]  # fmt: skip
    if args.torch_threads:
        cmd += ["--torch-threads", str(args.torch_threads)]
    if args.window_chunk:
        cmd += ["--window-chunk", str(args.window_chunk)]
    if args.no_bucket_check or not checks:
        cmd += ["--no-bucket-check"]
    if args.no_post or not checks:
        cmd += ["--no-post"]
    proc = subprocess.run(cmd, check=False, capture_output=True, text=True)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not lines:
        print(f"{impl} T={T}: failed (rc {proc.returncode})\n{proc.stderr[-2000:]}", flush=True)
        return None
    return json.loads(lines[-1][len("RESULT ") :])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=None, help="sequence lengths T")
    p.add_argument("--steps", type=int, default=None, help="respaced steps (default 50)")
    p.add_argument("--stride", type=int, default=20)
    p.add_argument("--sampler", default="official", choices=["official", "ddim", "ddpm"])
    p.add_argument("--repeats", type=int, default=None, help="timed runs per child after the compiling one (default 2; 0: time the first call, less its compile time)")
    p.add_argument(
        "--rounds", type=int, default=2,
        help="rounds per T; each round runs every implementation once, in turn (A/B)",
    )  # fmt: skip
    p.add_argument("--torch-repeats", type=int, default=1, help="timed torch runs per T")
    p.add_argument(
        "--torch-threads", type=int, default=None,
        help="torch intra-op threads (default torch's; 1 is faster on a loaded machine)",
    )  # fmt: skip
    p.add_argument("--window-chunk", type=int, default=None, help="windows per network call")
    p.add_argument("--model", default="official", choices=["official", "tiny"])
    p.add_argument(
        "--impls", nargs="+", default=["fast", "fast-bf16", "torch"],
        choices=list(JAX_IMPLS + TORCH_IMPLS),
    )  # fmt: skip
    p.add_argument("--quick", action="store_true", help="T = 100, 400; 10 steps; 2 repeats")
    p.add_argument("--hour", action="store_true", help=f"T = {HOUR_FRAMES:,}, --steps 2")
    p.add_argument("--compile-check", action="store_true", help="compile time vs steps")
    p.add_argument("--accuracy-max-T", type=int, default=1600, help=argparse.SUPPRESS)
    p.add_argument("--no-bucket-check", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--no-post", action="store_true",
                   help="skip timing the smoothing + tracker fit after the fast sample")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--T", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true", help="print one JSON line per row")
    args = p.parse_args(argv)
    # what `bodiff` does at start-up (BODIFF_MALLOC_DEFAULTS=1: glibc's defaults); each child
    # process (and the torch side) applies the same
    retain_freed_memory()  # the machine line says whether it applied
    if args.hour:
        args.sizes = args.sizes or [HOUR_FRAMES]
        args.steps = args.steps or 2
        args.repeats = 1 if args.repeats is None else args.repeats
        args.rounds = 1
        args.no_bucket_check = True
        args.impls = [i for i in args.impls if i in JAX_IMPLS]
    args.sizes = args.sizes or ([100, 400] if args.quick else [400, 1600, 6400])
    args.steps = args.steps or (10 if args.quick else 50)
    args.repeats = 2 if args.repeats is None else args.repeats

    if args.child is not None:
        fn = child_torch if args.child in TORCH_IMPLS else child_jax
        print("RESULT " + json.dumps(fn(args)), flush=True)
        return 0

    print(f"machine: {describe()}")
    print(f"load average at start: {load_average():.1f}")
    print(f"float32 GEMM peak (1536^3 matmul): {gemm_peak_gflops():.0f} GFLOP/s")
    if args.compile_check:
        compile_check(args)
        return 0
    if any(i in TORCH_IMPLS for i in args.impls):
        try:
            import torch

            print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
        except ImportError:
            print("torch not installed: no PyTorch rows")
            args.impls = [i for i in args.impls if i not in TORCH_IMPLS]
    print(
        f"model {args.model}, sampler {args.sampler}, steps {args.steps}, stride {args.stride}, "
        f"window_chunk {args.window_chunk or 'default'}; {args.rounds} round(s) per T, each "
        f"implementation once a round (a subprocess: compile + {args.repeats} timed runs; "
        f"{args.torch_repeats} for torch)"
    )
    header = (
        f"{'impl':>15} {'T':>7} {'win':>5} {'pad':>5} {'steps':>5} {'fps max':>8} {'median':>7} "
        f"{'min s':>8} {'compile s':>9} {'ms/win-fwd':>10} {'peak RSS MiB':>12} "
        f"{'RSS before':>10} {'fps(CPU t)':>10} {'vs torch':>8} {'load':>5}"
    )
    print(header)
    results = []
    for T in args.sizes:
        per_impl: dict[str, list[dict]] = {}
        order = sorted(args.impls, key=lambda i: i not in TORCH_IMPLS)  # torch first
        for rnd in range(args.rounds):  # rounds alternate the implementations (A/B)
            for impl in order:
                r = _run_child(args, impl, T, args.steps, checks=rnd == 0)
                if r is not None:
                    per_impl.setdefault(impl, []).append(r)
                    if args.rounds > 1:
                        print(
                            f"    (round {rnd + 1}: {impl} T={T} min {r['min_s']:.2f} s, "
                            f"load {r['load']:.1f})",
                            flush=True,
                        )
        merged = {impl: _merge(rs) for impl, rs in per_impl.items()}
        torch_min = merged["torch"]["min_s"] if "torch" in merged else None
        for impl in order:
            if impl not in merged:
                continue
            r = merged[impl]
            results.append(r)
            ratio = f"{torch_min / r['min_s']:7.2f}x" if torch_min else "       -"
            extra = ""
            if "device_peak_mib" in r:
                extra += f"  device peak {r['device_peak_mib']:.0f} MiB"
            if "recompiled_in_bucket" in r:
                extra += (
                    f"  T={r['bucket_check_T']} same bucket: "
                    f"{'RECOMPILED' if r['recompiled_in_bucket'] else 'no recompile'}"
                )
            if "post_s" in r:
                extra += (
                    f"  smoothing + tracker fit: {r['post_s']:.2f} s = "
                    f"{r['post_ms_per_frame']:.3f} ms a frame ({100 * r['post_s'] / r['min_s']:.1f}% "
                    "of sampling)"
                )
            if "bf16_vs_f32_max_abs" in r:
                extra += (
                    f"  bf16 vs f32 sample: max|d| {r['bf16_vs_f32_max_abs']:.3f}, "
                    f"mean {r['bf16_vs_f32_mean_deg']:.2f} deg"
                )
            print(
                f"{impl:>15} {r['T']:>7} {r['windows']:>5} {r['padded_windows']:>5} "
                f"{r['reverse_steps']:>5} {r['fps_max']:>8.1f} {r['fps_median']:>7.1f} "
                f"{r['min_s']:>8.2f} {r['compile_s']:>9.1f} {r['ms_per_window_forward']:>10.2f} "
                f"{r['peak_rss_mib']:>12.0f} {r['rss_model_mib']:>10.0f} "
                f"{r['fps_cpu_time']:>10.1f} {ratio} {r['load']:>5.1f}{extra}",
                flush=True,
            )
            if args.hour:
                per_step = r["min_s"] / r["reverse_steps"]
                est = per_step * 49
                how = "measured" if r["reverse_steps"] == 49 else (
                    f"estimate from {r['reverse_steps']} step(s)")
                print(
                    f"    one hour, 49 reverse steps ({how}): {est / 60:.1f} min = "
                    f"{T / est:.1f} frames/s; peak RSS {r['peak_rss_mib']:.0f} MiB, "
                    f"{r['peak_rss_mib'] - r['rss_model_mib']:.0f} MiB above the RSS before "
                    f"sampling ({(r['peak_rss_mib'] - r['rss_model_mib']) / (T / 1000):.1f} "
                    f"MiB per 1000 frames)"
                )
            if args.json:
                print(json.dumps(r))
    print(f"load average at end: {load_average():.1f}")
    return 0 if results else 1


if __name__ == "__main__":
    sys.exit(main())
