"""One training process of tests/test_distributed.py (run as a script, one JAX per process).

    python distributed_worker.py --run WORKDIR STEPS OUT.npz [--run ...] \
        [--coordinator HOST:PORT --num-processes N --process-id I --heartbeat-timeout-s S]

Each --run trains test_train's tiny DiT (no warm-up: every step a real update, loss logged
every step) on its in-memory split to STEPS steps in WORKDIR (resuming what is there), then
process 0 writes the parameters' leaves to OUT.npz (arr_0, arr_1, ... in tree order) and
prints "DONE <step>". A run that loses its peers exits as `bodiff train` does (one line,
status 1).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--run", nargs=3, action="append", required=True,
                   metavar=("WORKDIR", "STEPS", "OUT"))
    p.add_argument("--coordinator")
    p.add_argument("--num-processes", type=int)
    p.add_argument("--process-id", type=int)
    p.add_argument("--heartbeat-timeout-s", type=int, default=100)
    args = p.parse_args(argv)

    from bodiff_jax import distributed as D

    settings = D.resolve(D.DistributedOptions(
        coordinator=args.coordinator, num_processes=args.num_processes,
        process_id=args.process_id, init_timeout_s=60,
        heartbeat_timeout_s=args.heartbeat_timeout_s), {})
    D.initialize(settings)

    import jax
    import numpy as np
    from test_train import MemorySplit, tiny_config

    from bodiff_jax import train

    for workdir, steps, out in args.run:
        cfg = tiny_config(warmup_steps=0, num_steps=int(steps), log_every=1, ckpt_every=1000)
        try:
            state = train.train_and_evaluate(cfg, workdir, splits=(MemorySplit(), None),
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
