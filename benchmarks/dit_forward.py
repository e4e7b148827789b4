"""Denoiser forward speed: ms per window, GFLOP/s and % of a GEMM peak measured in the same run.

    python benchmarks/dit_forward.py                      # batches 1, 64, 256; all variants
    python benchmarks/dit_forward.py --batches 1 64 --rounds 5
    python benchmarks/dit_forward.py --no-torch --json

Variants (official-size DiT, random init, W = 41, one t shared by the batch as in a sampler
step):
  reference      `models.denoise` (the NNX model; cond, time embedding and adaLN per call)
  fast-f32       models/dit_fast.py on prepared weights: the per-step part only (x_t -> out
                 with the condition term and the step's modulations precomputed; what a
                 sampler step runs)
  fast-bf16      the same with bfloat16 GEMM operands (float32 accumulation)
  torch          benchmarks/torch_reference.py's TorchDiT (same network, PyTorch, CPU), when
                 torch is installed, with its default threads; "torch-1thr" with one thread
                 (on a loaded machine OpenMP's spinning barriers make 2 threads far slower
                 than 1); "torch-bf16" under CPU autocast with --torch-bf16
Rounds alternate the variants (A/B interleaved) so that a busy machine slows all alike; each
round times `--calls` calls, and the table gives the min and median over rounds. GFLOP/s use
one FLOP count for every variant: the reference network's multiply-adds x 2 (0.96 GFLOP a
window, including its per-window time embedding and adaLN), i.e. useful work per second.
"GEMM peak" is a 1536^3 float32 jnp.matmul timed in every round (best round). "cpu ms/win"
is process CPU time per window: on a loaded machine it tracks the work done independent of
waiting for the cores (it includes spin-waiting threads, so it is an upper bound).
Runs unchanged on a GPU (then the torch column uses CUDA when torch sees it).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bodiff_jax.machine import describe, load_average


def load() -> str:
    return f"load average {load_average():.1f}"


def window_flops(config) -> float:
    """FLOPs (2 x multiply-adds) of one W-frame window through the reference network."""
    d, w, hm, L = config.width, config.window, config.mlp_hidden, config.depth
    per_token = (
        config.token_dim * d  # input projection
        + L * (d * 3 * d + d * d + 2 * d * hm)  # qkv, proj, fc1, fc2
        + d * config.token_dim  # output_proj
        + config.num_joints * config.in_channels * config.out_channels  # feats_out
        + 3 * config.num_joints * config.cond_feats  # cond_proj
    )
    attention = L * 2 * w * w * d  # q k^T and p v per block
    per_window = config.time_freq_dim * d + d * d + d * L * 6 * d  # time MLP + adaLN
    return 2.0 * (w * per_token + attention + per_window)


class Timer:
    """Wall and process-CPU seconds of `calls` back-to-back calls of fn()."""

    def __init__(self, fn, calls: int):
        self.fn, self.calls = fn, calls
        self.wall: list[float] = []
        self.cpu: list[float] = []

    def round(self):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(self.calls):
            self.fn()
        self.wall.append((time.perf_counter() - t0) / self.calls)
        self.cpu.append((time.process_time() - c0) / self.calls)


_PARAMS = {}


def _params(config):
    from bodiff_jax import models

    if config not in _PARAMS:
        _PARAMS[config] = jax.jit(models.init_params, static_argnums=1)(jax.random.key(0), config)
    return _PARAMS[config]


def jax_variants(config, batch: int, with_reference: bool):
    from bodiff_jax import models
    from bodiff_jax.models import dit_fast

    params = _params(config)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((batch, config.window, 22, 6)), jnp.float32)
    sparse = jnp.asarray(rng.standard_normal((batch, config.window, 54)) * 0.3, jnp.float32)
    t = jnp.int32(500)
    out = {}
    if with_reference:
        ref = jax.jit(models.denoise, static_argnums=1)
        out["reference"] = lambda: ref(params, config, x, t, sparse).block_until_ready()
    step = jax.jit(dit_fast.denoise_prepared, static_argnums=1)
    for name, dtype in (("fast-f32", jnp.float32), ("fast-bf16", jnp.bfloat16)):
        prepared = jax.jit(
            lambda p, dtype=dtype: dit_fast.prepare_inference(p, config, dtype=dtype)
        )(params)
        mods = dit_fast.time_modulations(prepared, config, t)
        cond = dit_fast.condition_term(prepared, config, sparse)

        def run(prepared=prepared, mods=mods, cond=cond):
            return step(prepared, config, x, mods, cond).block_until_ready()

        out[name] = run
    return params, out


def torch_variants(params, config, batch: int, bf16: bool):
    try:
        import torch
    except ImportError:
        return {}
    import torch_sampler_reference as ts

    device = "cuda" if torch.cuda.is_available() else "cpu"
    model = ts.official_model(params).to(device)
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.standard_normal((batch, config.window, 22, 6)).astype(np.float32))
    sparse = torch.from_numpy(
        (rng.standard_normal((batch, config.window, 54)) * 0.3).astype(np.float32)
    )
    x, sparse = x.to(device), sparse.to(device)
    t = torch.full((batch,), 500, dtype=torch.long, device=device)

    def sync():
        if device == "cuda":
            torch.cuda.synchronize()

    def run():
        with torch.no_grad():
            model(x, t, sparse)
        sync()

    threads = torch.get_num_threads()

    def run_one_thread():  # OpenMP's spin-waits make 2 threads slow on a shared machine
        torch.set_num_threads(1)
        try:
            run()
        finally:
            torch.set_num_threads(threads)

    out = {"torch": run}
    if device == "cpu" and threads > 1:
        out["torch-1thr"] = run_one_thread
    if bf16:

        def run_bf16():
            with torch.no_grad(), torch.autocast(device, dtype=torch.bfloat16):
                model(x, t, sparse)
            sync()

        out["torch-bf16"] = run_bf16
    return out


def gemm_fn(n: int = 1536):
    a = jnp.ones((n, n), jnp.float32) * 0.5
    f = jax.jit(lambda x, y: x @ y)
    return (lambda: f(a, a).block_until_ready()), 2.0 * n**3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 256])
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds per batch")
    ap.add_argument("--seconds", type=float, default=0.5, help="target time of one round")
    ap.add_argument("--no-torch", action="store_true")
    ap.add_argument("--torch-bf16", action="store_true", help="also torch under bf16 autocast")
    ap.add_argument("--no-reference", action="store_true", help="skip models.denoise")
    ap.add_argument("--json", action="store_true", help="print one JSON line per batch")
    args = ap.parse_args(argv)

    from bodiff_jax.models import DiTConfig

    config = DiTConfig.official()
    flops = window_flops(config)
    print(f"machine: {describe()}")
    print(f"{load()} (start)")
    if not args.no_torch:
        try:
            import torch

            print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
        except ImportError:
            print("torch not installed: no PyTorch column")
    print(f"official DiT, W = {config.window}: {flops / 1e9:.3f} GFLOP a window (reference count)")
    gemm, gemm_flops = gemm_fn()
    gemm()
    results = []
    for batch in args.batches:
        params, variants = jax_variants(config, batch, not args.no_reference)
        if not args.no_torch:
            variants.update(torch_variants(params, config, batch, args.torch_bf16))
        timers = {}
        for name, fn in variants.items():  # compile / warm up, then size a round
            fn()
            t0 = time.perf_counter()
            fn()
            calls = max(1, int(args.seconds / max(time.perf_counter() - t0, 1e-6)))
            timers[name] = Timer(fn, calls)
        peak = Timer(gemm, 3)
        for _ in range(args.rounds):
            peak.round()
            for tm in timers.values():
                tm.round()
        peak_gflops = gemm_flops / min(peak.wall) / 1e9
        peak_cpu_gflops = gemm_flops / min(peak.cpu) / 1e9
        print(
            f"\nbatch {batch} ({batch * config.window} tokens), {args.rounds} rounds; "
            f"GEMM peak {peak_gflops:.0f} GFLOP/s wall (best round), "
            f"{peak_cpu_gflops:.0f} GFLOP per CPU-second; {load()}"
        )
        print(
            f"  {'variant':11s} {'ms/win min':>10s} {'median':>8s} {'GFLOP/s':>8s} "
            f"{'% peak':>7s} {'cpu ms/win':>10s} {'% cpu-peak':>10s} {'vs torch':>8s}"
        )
        row = {"batch": batch, "gemm_peak_gflops": peak_gflops,
               "gemm_peak_cpu_gflops": peak_cpu_gflops, "load": load_average()}  # fmt: skip
        torch_min = min(timers["torch"].wall) if "torch" in timers else None
        for name, tm in timers.items():
            best, med, cpu = min(tm.wall), statistics.median(tm.wall), min(tm.cpu)
            gf = batch * flops / best / 1e9
            cpu_pct = 100 * batch * flops / cpu / 1e9 / peak_cpu_gflops
            ratio = f"{torch_min / best:7.2f}x" if torch_min else "       -"
            print(
                f"  {name:11s} {1e3 * best / batch:10.2f} {1e3 * med / batch:8.2f} {gf:8.0f} "
                f"{100 * gf / peak_gflops:6.0f}% {1e3 * cpu / batch:10.2f} {cpu_pct:9.0f}% "
                f"{ratio}"
            )
            row[name] = {"ms_per_window_min": 1e3 * best / batch,
                         "ms_per_window_median": 1e3 * med / batch, "gflops": gf,
                         "cpu_ms_per_window": 1e3 * cpu / batch}  # fmt: skip
        results.append(row)
        if args.json:
            print(json.dumps(row))
    print(f"\n{load()} (end); 'vs torch' = torch time / this variant's time (> 1: faster)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
