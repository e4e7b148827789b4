"""One training process of tests/test_distributed.py (run as a script, one JAX per process).

    python distributed_worker.py --run WORKDIR STEPS[:BUDGET_S] OUT.npz [--run ...] \
        [--coordinator HOST:PORT --num-processes N --process-id I --heartbeat-timeout-s S]

Each --run trains test_train's tiny config (no warm-up: every step a real update, loss logged
every step) on its in-memory split to STEPS steps (or until BUDGET_S seconds of training) in
WORKDIR (resuming what is there), with
a linear model in place of the DiT (`linear_model`: what is tested is how processes share the
work, and a DiT step takes tens of seconds to compile on a loaded CPU), then
process 0 writes the parameters' leaves to OUT.npz (arr_0, arr_1, ... in tree order); every
process prints "DONE <step>". A run that loses its peers exits as `bodiff train` does (one line,
status 1).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def linear_model():
    """(init_fn, loss_fn): x0 ~ sparse @ w + b, with noise drawn from the step's key added to
    the target (so the key schedule matters), mean squared error."""
    import jax
    import jax.numpy as jnp

    def init_fn(key):
        return {"w": 0.05 * jax.random.normal(key, (54, 22 * 6)), "b": jnp.zeros((22 * 6,))}

    def loss_fn(params, key, batch):
        x0 = batch["x0"].reshape(batch["x0"].shape[:2] + (-1,))  # (B, W, 132)
        pred = batch["sparse"] @ params["w"] + params["b"]
        target = x0 + 0.01 * jax.random.normal(key, x0.shape)
        mse = jnp.mean((pred - target) ** 2)
        return mse, {"mse": mse}

    return init_fn, loss_fn


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--run", nargs=3, action="append", required=True,
                   metavar=("WORKDIR", "STEPS", "OUT"))
    p.add_argument("--coordinator")
    p.add_argument("--num-processes", type=int)
    p.add_argument("--process-id", type=int)
    p.add_argument("--heartbeat-timeout-s", type=int, default=100)
    args = p.parse_args(argv)

    from bodiff_jax.training import distributed as D

    settings = D.resolve(D.DistributedOptions(
        coordinator=args.coordinator, num_processes=args.num_processes,
        process_id=args.process_id, init_timeout_s=60,
        heartbeat_timeout_s=args.heartbeat_timeout_s), {})
    D.initialize(settings)

    import jax
    import numpy as np
    from test_train import MemorySplit, tiny_config

    from bodiff_jax.training import train

    init_fn, loss_fn = linear_model()
    for workdir, steps, out in args.run:
        steps, _, budget = steps.partition(":")
        cfg = tiny_config(warmup_steps=0, num_steps=int(steps), log_every=1, ckpt_every=1000,
                          time_budget_s=float(budget) if budget else None)
        try:
            state = train.train_and_evaluate(cfg, workdir, splits=(MemorySplit(), None),
                                             loss_fn=loss_fn, init_fn=init_fn,
                                             distributed=settings)
        except D.PeerLostError as err:
            D.exit_lost("distributed_worker", err)
        if jax.process_index() == 0:
            leaves = [np.asarray(x.addressable_data(0)) for x in jax.tree.leaves(state.params)]
            np.savez(out, *leaves)
        print(f"DONE {int(state.step)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
