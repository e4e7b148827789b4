"""The DiT block stack under differentiation: `lax.scan` (models/dit.py `run_blocks`, what
training uses) against the plain unrolled loop, for one training step of a given DiT size.

    python benchmarks/block_stack.py DEPTH WIDTH BATCH     # e.g. 2 160 64 (the demo's DiT)
    N=10 ROUNDS=3 python benchmarks/block_stack.py 12 384 16

Both variants are compiled in one process and timed in alternating rounds (A/B), N steps a
round, so that a busy machine slows both alike; wall and process CPU ms a step are printed.
The recipe's training config (x0, fixed variance, AdamW + clip + EMA) at the given size.
"""

import os
import sys
import time

import jax
import numpy as np

from bodiff_jax.training import train
from bodiff_jax.training import steps
from bodiff_jax.configs import recipes
from bodiff_jax.machine import describe
from bodiff_jax.models import DiTConfig, dit


def main() -> int:
    depth, width, batch = (int(a) for a in (sys.argv[1:4] + ["2", "160", "64"][len(sys.argv) - 1:]))
    model = DiTConfig(width=width, depth=depth, heads=4 if width < 384 else 6, window=41,
                      learn_sigma=False)
    cfg = recipes.experiment_config(model, name="bench", data_root=None, budget_s=150.0,
                                    batch_size=batch)
    print(f"machine: {describe()}")
    print(f"DiT depth {depth} width {width}, batch {batch}")
    mesh = steps.make_mesh(jax.devices()[:1])
    rep = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    rng = np.random.default_rng(0)
    batch_arrays = steps.shard_batch(
        {"x0": rng.uniform(-1, 1, (batch, 41, 22, 6)).astype(np.float32),
         "sparse": rng.normal(0, 1, (batch, 41, 54)).astype(np.float32)}, mesh)
    sched = jax.device_put(np.asarray([1000, 100], np.int32), rep)
    key = jax.random.key(1)
    scanned = dit.run_blocks
    variants = {"scan": scanned,
                "unroll": lambda s, h, m, heads: dit._blocks_unrolled(s, h, m, heads)}
    runs = {}
    for name, fn in variants.items():
        dit.run_blocks = fn  # traced on the first call below
        k = train._step_key(cfg)
        opt, step_fn, _ = train._build_step_fns(train.make_loss_fn(k), k.train, mesh)
        state = jax.device_put(steps.init_train_state(jax.random.key(0),
                                                      steps.make_init_fn(cfg), opt), rep)
        t0 = time.perf_counter()
        state, m = step_fn(state, key, batch_arrays, sched)
        jax.block_until_ready(m)
        print(f"{name}: compile + first step {time.perf_counter() - t0:.1f} s", flush=True)
        runs[name] = [step_fn, state]
    dit.run_blocks = scanned
    n, rounds = int(os.environ.get("N", "10")), int(os.environ.get("ROUNDS", "3"))
    res = {k: [] for k in runs}
    for r in range(rounds):
        for name, st in runs.items():
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(n):
                st[1], m = st[0](st[1], key, batch_arrays, sched)
            jax.block_until_ready((st[1], m))
            res[name].append(((time.perf_counter() - t0) / n, (time.process_time() - c0) / n))
            print(f"round {r} {name}: wall {res[name][-1][0] * 1e3:.1f} ms, cpu "
                  f"{res[name][-1][1] * 1e3:.1f} ms, load {os.getloadavg()[0]:.1f}", flush=True)
    for name, v in res.items():
        print(f"{name}: median wall {np.median([a for a, _ in v]) * 1e3:.1f} ms a step, cpu "
              f"{np.median([b for _, b in v]) * 1e3:.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
