"""Training throughput: samples/s of one full training step (forward, backward, AdamW, EMA).

    python benchmarks/train_step.py                    # official DiT (21.9 M), batch 64, W 41
    python benchmarks/train_step.py --model tiny --batch 64 --rounds 5
    python benchmarks/train_step.py --no-torch
    python benchmarks/train_step.py --model demo --no-torch   # the demo's BoDiffusion (x0)

Times the JAX step that `train_and_evaluate` runs (bodiff_jax.training.train, donated state, EMA) on
every JAX device kind present (CPU always; GPU when there is one) and, when torch is
installed, the PyTorch implementation of the same network and loss in
benchmarks/torch_reference.py (CPU; and CUDA when available), in the same process. Rounds
alternate JAX and PyTorch so that a busy machine slows both alike; the median round is
reported. Prints the machine, a table, the JAX / PyTorch ratio, and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np

from bodiff_jax.machine import cpu_model, describe, load_average, retain_freed_memory

sys.path.insert(0, str(Path(__file__).resolve().parent))  # torch_reference beside this file


def machine_info() -> dict:
    """The machine as JSON fields (the bodiff_jax.machine figures)."""
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "load_1min": round(load_average(), 2),
            "python": platform.python_version(), "jax": jax.__version__,
            "jax_devices": [str(d) for d in jax.devices()], "describe": describe()}


def make_batch(batch: int, window: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(-1, 1, (batch, window, 22, 6)).astype(np.float32)
    sparse = rng.normal(0, 1, (batch, window, 54)).astype(np.float32)
    return x0, sparse


class JaxRunner:
    def __init__(self, model_config, batch: int, device, predict: str = "eps",
                 compute_dtype: str = "float32"):
        from bodiff_jax.training import train
        from bodiff_jax.training import steps
        from bodiff_jax.config import DataConfig, ExperimentConfig, TrainConfig
        from bodiff_jax.diffusion.schedule import DiffusionConfig

        self.cfg = ExperimentConfig(name="bench", model=model_config,
                                    diffusion=DiffusionConfig(predict=predict),
                                    data=DataConfig(window=model_config.window),
                                    train=TrainConfig(batch_size=batch,
                                                      compute_dtype=compute_dtype))
        mesh = steps.make_mesh([device])
        optimizer, self.step_fn, _ = train._cached_step_fns(train._step_key(self.cfg), mesh)
        rep = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
        init = steps.init_train_state(jax.random.key(0), steps.make_init_fn(self.cfg),
                                      optimizer)
        self.state = jax.device_put(init, rep)
        self.key = jax.random.key(1)
        x0, sparse = make_batch(batch, model_config.window)
        self.batch = steps.shard_batch({"x0": x0, "sparse": sparse}, mesh)
        t0 = time.perf_counter()
        self.run(1)
        self.compile_s = time.perf_counter() - t0

    def run(self, steps: int) -> float:
        t0 = time.perf_counter()
        for _ in range(steps):
            self.state, metrics = self.step_fn(self.state, self.key, self.batch)
        jax.block_until_ready((self.state, metrics))
        return time.perf_counter() - t0


class TorchRunner:
    def __init__(self, model_config, batch: int, device: str):
        import torch
        import torch_reference as ref

        self.torch = torch
        self.device = device
        c = model_config
        model = ref.TorchDiT(width=c.width, depth=c.depth, heads=c.heads, mlp_ratio=c.mlp_ratio,
                             joints=c.num_joints, feats=c.feats, cond_dim=c.cond_dim,
                             freq_dim=c.time_freq_dim, window=c.window).to(device)
        self.num_params = ref.count_params(model)
        self.trainer = ref.TorchTrainer(model)
        self.trainer.diffusion.t = {k: v.to(device) for k, v in self.trainer.diffusion.t.items()}
        if device != "cpu":
            self.trainer.generator = torch.Generator(device=device).manual_seed(0)
        x0, sparse = make_batch(batch, c.window)
        self.x0 = torch.tensor(x0, device=device)
        self.sparse = torch.tensor(sparse, device=device)
        self.run(1)

    def _sync(self):
        if self.device != "cpu":
            self.torch.cuda.synchronize()

    def run(self, steps: int) -> float:
        self._sync()
        t0 = time.perf_counter()
        for _ in range(steps):
            loss = self.trainer.step(self.x0, self.sparse)
        float(loss.detach())
        self._sync()
        return time.perf_counter() - t0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", choices=["official", "tiny", "demo"], default="official",
                        help="demo: the CPU-size BoDiffusion of `bodiff demo` (DiT 160 x 2, "
                             "4 heads, x0 prediction; JAX only: the PyTorch loss is eps)")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=5, help="steps a timed round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--no-torch", action="store_true")
    parser.add_argument("--jax-dtypes", nargs="+", default=["float32"],
                        choices=["float32", "bfloat16"],
                        help="TrainConfig.compute_dtype of the JAX step(s) timed")
    args = parser.parse_args(argv)
    # what `bodiff` does at start-up, before JAX's threads exist (BODIFF_MALLOC_DEFAULTS=1:
    # glibc's own allocator behaviour); it applies to the PyTorch side of the run as well
    retain_freed_memory()  # the machine line says whether it applied

    from bodiff_jax.models import DiTConfig, count_params, init_params

    predict = "eps"
    if args.model == "official":
        model_config = DiTConfig.official()
    elif args.model == "tiny":
        model_config = DiTConfig.tiny()
    else:
        model_config, predict = DiTConfig(width=160, depth=2, heads=4), "x0"
        args.no_torch = True
    n_params = count_params(jax.eval_shape(lambda: init_params(jax.random.key(0),
                                                               model_config)))
    info = machine_info()
    print(f"machine: {info['describe']}")
    print(f"model: DiT {args.model} ({n_params:,} parameters), batch {args.batch}, "
          f"window {model_config.window}; {args.rounds} rounds x {args.steps} steps")

    runners: dict[str, object] = {}
    platforms = sorted({d.platform for d in jax.devices()} | {"cpu"})
    for plat in platforms:
        device = jax.devices(plat)[0]
        for dt in args.jax_dtypes:
            name = f"jax-{plat}" + ("" if dt == "float32" else "-bf16")
            runners[name] = JaxRunner(model_config, args.batch, device, predict, dt)
            print(f"  {name}: compiled + first step {runners[name].compile_s:.1f} s")
    torch_version = None
    if not args.no_torch:
        try:
            import torch
        except ImportError:
            print("torch not installed: PyTorch side skipped "
                  "(pip install 'bodiff-jax[torch]' or torch>=2.4)")
        else:
            torch_version = torch.__version__
            print(f"  torch {torch_version}, {torch.get_num_threads()} threads")
            runners["torch-cpu"] = TorchRunner(model_config, args.batch, "cpu")
            if torch.cuda.is_available():
                runners["torch-cuda"] = TorchRunner(model_config, args.batch, "cuda")
            tp = runners["torch-cpu"].num_params
            if tp != n_params:
                print(f"  WARNING: PyTorch model has {tp:,} parameters, JAX {n_params:,}")

    times: dict[str, list[float]] = {name: [] for name in runners}
    for _ in range(args.rounds):
        for name, runner in runners.items():
            times[name].append(runner.run(args.steps) / args.steps)

    results = {}
    print(f"\nload average after the rounds: {load_average():.1f}")
    print(f"{'implementation':<14} {'s/step':>9} {'steps/s':>8} {'samples/s':>11}")
    for name, ts in times.items():
        med = statistics.median(ts)
        results[name] = {"s_per_step": med, "samples_per_s": args.batch / med,
                         "rounds_s_per_step": ts}
        print(f"{name:<14} {med:>9.4f} {1 / med:>8.2f} {args.batch / med:>11.1f}")
    for plat in ("cpu", "cuda"):
        tname = f"torch-{plat}"
        for suffix in ("", "-bf16"):
            jname = ("jax-cpu" if plat == "cpu" else "jax-gpu") + suffix
            if jname in results and tname in results:
                ratio = results[jname]["samples_per_s"] / results[tname]["samples_per_s"]
                results[f"ratio_{plat}{suffix}"] = ratio
                print(f"JAX{suffix} / PyTorch on {plat}: {ratio:.2f}x samples/s")
    print("JSON " + json.dumps({"machine": info, "model": args.model, "params": n_params,
                                "batch": args.batch, "torch": torch_version,
                                "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
