"""The DiT's written VJPs against plain autodiff, one training step A/B in one process.

    python benchmarks/written_vjps.py                       # the CPU recipe's DiT (160 x 2)
    python benchmarks/written_vjps.py --model official --rounds 8 --steps 2
    python benchmarks/written_vjps.py --variants written plain-io

models/dit.py differentiates two things by hand: the LayerNorm + adaLN modulation
(`models.layers.norm_modulate`, textbook LayerNorm backward) and the token embedding / output
projection (`dit.embed_tokens`, `dit.project_out`: the folded linear maps). Each variant
swaps some of them for their plain, autodiff-differentiated functions and builds the same
training step (the recipe's loss, AdamW, clip, EMA; batch 64):

  written    what the package runs
  plain-io   embed_tokens / project_out differentiated by autodiff (the unfolded layers)
  plain-norm norm_modulate differentiated by autodiff
  plain      both

Variants are compiled first, then timed in alternating rounds (the order reversed every
other round) so that a machine whose speed drifts slows them alike; ms a step, min and
median over rounds, and each variant's speed-up of "written" over it are printed with the
machine.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np

from bodiff_jax.training import train
from bodiff_jax.training import steps
from bodiff_jax.configs import recipes
from bodiff_jax.machine import describe, load_average
from bodiff_jax.models import DiTConfig, dit
from bodiff_jax.models.layers import layer_norm, modulate

sys.path.insert(0, str(Path(__file__).resolve().parent))  # train_step, beside this file
from train_step import make_batch

WRITTEN = {"norm_modulate": dit.norm_modulate, "embed_tokens": dit.embed_tokens,
           "project_out": dit.project_out}
PLAIN = {"norm_modulate": lambda x, shift, scale, eps=1e-6: modulate(layer_norm(x, eps),
                                                                      shift, scale),
         "embed_tokens": dit.embed_tokens.fun, "project_out": dit.project_out.fun}
VARIANTS = {"written": (), "plain-io": ("embed_tokens", "project_out"),
            "plain-norm": ("norm_modulate",),
            "plain": ("norm_modulate", "embed_tokens", "project_out")}


def experiment(model: str):
    """The training config of `model`: "cpu" (the demo's recipe) or "official" (the paper
    recipe's loss: eps, learned range variance)."""
    if model == "official":
        return recipes.experiment_config(DiTConfig.official(), name="bench", data_root=None,
                                         budget_s=None, size="paper", batch_size=64)
    return recipes.experiment_config(recipes.bodiffusion_model(size="cpu"), name="bench",
                                     data_root=None, budget_s=150.0, batch_size=64)


class Step:
    """One compiled training step of `cfg` with the module functions `swapped` to plain."""

    def __init__(self, cfg, swapped):
        for name, fn in WRITTEN.items():
            setattr(dit, name, PLAIN[name] if name in swapped else fn)
        try:
            mesh = steps.make_mesh(jax.devices()[:1])
            rep = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
            x0, sparse = make_batch(cfg.train.batch_size, cfg.model.window)
            self.batch = steps.shard_batch({"x0": x0, "sparse": sparse}, mesh)
            self.schedule = jax.device_put(np.asarray([1000, 100], np.int32), rep)
            train._cached_step_fns.cache_clear()  # a fresh step, traced with this variant
            opt, self.step_fn, _ = train._cached_step_fns(train._step_key(cfg), mesh)
            self.state = jax.device_put(
                steps.init_train_state(jax.random.key(0), steps.make_init_fn(cfg), opt), rep)
            self.key = jax.random.key(1)
            t0 = time.perf_counter()
            self.run(1)  # traced and compiled here, with the swapped functions
            self.compile_s = time.perf_counter() - t0
        finally:
            for name, fn in WRITTEN.items():
                setattr(dit, name, fn)
            train._cached_step_fns.cache_clear()

    def run(self, steps: int) -> float:
        t0 = time.perf_counter()
        for _ in range(steps):
            self.state, metrics = self.step_fn(self.state, self.key, self.batch, self.schedule)
        jax.block_until_ready((self.state, metrics))
        return (time.perf_counter() - t0) / steps


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", choices=("cpu", "official"), default="cpu")
    parser.add_argument("--variants", nargs="+", choices=tuple(VARIANTS),
                        default=["written", "plain-io", "plain-norm", "plain"])
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--steps", type=int, default=10, help="steps a round")
    args = parser.parse_args(argv)
    if "written" not in args.variants:
        args.variants.insert(0, "written")
    cfg = experiment(args.model)
    m = cfg.model
    print(f"machine: {describe()}")
    print(f"model: DiT {m.width} x {m.depth}, {m.heads} heads, predict "
          f"{cfg.diffusion.predict}, learn_sigma {m.learn_sigma}, batch {cfg.train.batch_size}; "
          f"{args.rounds} rounds x {args.steps} steps")
    steps = {}
    for name in args.variants:
        steps[name] = Step(cfg, VARIANTS[name])
        print(f"  {name:<10} compiled in {steps[name].compile_s:.1f} s", flush=True)
    times = {name: [] for name in steps}
    for r in range(args.rounds):
        order = list(steps) if r % 2 == 0 else list(reversed(steps))
        for name in order:
            times[name].append(steps[name].run(args.steps))
    base = statistics.median(times["written"])
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"{name:<10} min {1e3 * min(ts):8.1f}  median {1e3 * med:8.1f} ms a step   "
              f"written is {med / base:.3f}x (medians), {min(ts) / min(times['written']):.3f}x "
              f"(mins) faster")
    print(f"load average after: {load_average():.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
