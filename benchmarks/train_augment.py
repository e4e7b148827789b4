"""What training-window augmentation costs a training step: the demo's BoDiffusion (DiT 2 x 160,
batch 64) on the bundled synthetic set, without augmentation, with the recipe's augmentation
made in the loop's background thread (data.windows.Prefetcher, what training does), and with it made
in the loop itself (no prefetch), each for --steps steps.

    python benchmarks/train_augment.py [--steps 60] [--batch-size 64]

Prints the machine, then ms a step (the mean over the logged steps after the first, which
compiles) and ms a batch of the sampler alone for each way.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--batch-size", type=int, default=64)
    args = p.parse_args(argv)

    import dataclasses

    from bodiff_jax.training import train
    from bodiff_jax.configs import recipes
    from bodiff_jax.data.augment import AugmentConfig
    from bodiff_jax.data.prepare import prepare_synthetic_default
    from bodiff_jax.data.splits import open_split
    from bodiff_jax.machine import describe

    root = prepare_synthetic_default(progress=False)
    splits = (open_split(root, "train"), None)
    print(f"machine: {describe()}")
    base = recipes.experiment_config(recipes.bodiffusion_model(), name="bench", data_root=root,
                                     budget_s=None, train_steps=args.steps,
                                     batch_size=args.batch_size)
    base = dataclasses.replace(base, train=dataclasses.replace(
        base.train, log_every=10, progress_bar=False))

    class Serial:  # the batches made in the loop (no background thread)
        def __init__(self, sampler, depth=0):
            self.next, self.close = sampler.next, lambda: None

    ways = (("off", AugmentConfig(), False), ("recipe, prefetched", recipes.RECIPE_AUGMENT, False),
            ("recipe, in the loop", recipes.RECIPE_AUGMENT, True))
    print(f"{'augmentation':>22} {'ms/step':>8} {'sampler ms/batch':>17}")
    for name, aug, serial in ways:
        cfg = dataclasses.replace(base, data=dataclasses.replace(base.data, augment=aug))
        sampler = train.train_sampler(cfg, splits[0], args.batch_size)
        sampler.next()
        t0 = time.perf_counter()
        for _ in range(10):
            sampler.next()
        batch_ms = (time.perf_counter() - t0) / 10 * 1e3
        saved = train.Prefetcher
        if serial:
            train.Prefetcher = Serial
        try:
            with tempfile.TemporaryDirectory() as tmp:
                train.train_and_evaluate(cfg, tmp, splits=splits)
                rec = [json.loads(line) for line in (Path(tmp) / "metrics.jsonl").read_text()
                       .splitlines() if "steps_per_s" in line]
        finally:
            train.Prefetcher = saved
        rates = [r["steps_per_s"] for r in rec[1:]]  # the first record holds the compile
        step_ms = 1e3 * len(rates) / sum(rates) if rates else float("nan")
        print(f"{name:>22} {step_ms:>8.1f} {batch_ms:>17.2f}", flush=True)
    print(f"machine: {describe()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
