"""Training-window throughput on the prepared default synthetic set.

    python benchmarks/data_windows.py [--seconds 2] [--batch-sizes 64 512]

Prints batches/s and samples/s of WindowSampler (41-frame windows, x0 + sparse) at each batch
size, from the memory-mapped split and from a copy in RAM, plus the machine. A batch of 512 is
15.6 MB of float32, so the gather is bound by memory bandwidth (compare one memcpy of the same
size, printed last). A train step of the official model at batch 512 takes tens of
milliseconds, so the sampler has to give well over 10 batches/s at 512 to stay out of the way.
"""

from __future__ import annotations

import argparse
import sys
import time


def bench(sampler, seconds: float) -> tuple[float, int]:
    sampler.next()  # warm the page cache / first call
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        sampler.next()
        n += 1
    return n / (time.perf_counter() - t0), n


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[64, 512])
    p.add_argument("--window", type=int, default=41)
    p.add_argument("--augment", action="store_true",
                   help="also time augmented windows (yaw, mirror, stretch, noise, dropouts)")
    args = p.parse_args(argv)

    from bodiff_jax.data.prepare import prepare_synthetic_default
    from bodiff_jax.data.splits import open_split
    from bodiff_jax.data.windows import WindowSampler
    from bodiff_jax.machine import describe

    t0 = time.perf_counter()
    out = prepare_synthetic_default(progress=False)
    ready = time.perf_counter() - t0
    split = open_split(out, "train")
    print(f"machine: {describe()}")
    print(f"data: {split!r} (prepare_synthetic_default: {ready:.1f} s, imports included)")
    print(f"{'batch':>6} {'storage':>8} {'batches/s':>10} {'samples/s':>11} {'ms/batch':>9}")
    for bs in args.batch_sizes:
        for in_memory in (False, True):
            s = WindowSampler(split, window=args.window, batch_size=bs, seed=0, in_memory=in_memory)
            rate, _ = bench(s, args.seconds)
            print(
                f"{bs:>6} {'RAM' if in_memory else 'mmap':>8} {rate:>10.1f} "
                f"{rate * bs:>11.0f} {1e3 / rate:>9.2f}"
            )
    if args.augment:
        from bodiff_jax.data.augment import AugmentConfig

        configs = {
            "yaw": AugmentConfig(yaw=True),
            "yaw+mirror": AugmentConfig(yaw=True, mirror_prob=0.5),
            # all of them: the recipe's (bodiff_jax.configs.recipes.RECIPE_AUGMENT)
            "all": AugmentConfig(yaw=True, mirror_prob=0.5, stretch=(0.8, 1.25),
                                 pos_noise_m=0.005, rot_noise_deg=1.0, dropout_prob=0.1),
        }
        for bs in args.batch_sizes:
            for name, aug in configs.items():
                # mmap: what the training loop reads (train.train_sampler)
                for in_memory in (False, True):
                    s = WindowSampler(split, window=args.window, batch_size=bs, seed=0,
                                      in_memory=in_memory, augment=aug)
                    rate, _ = bench(s, args.seconds)
                    where = ("RAM+" if in_memory else "mmap+") + name
                    print(f"{bs:>6} {where:>8} {rate:>10.1f} {rate * bs:>11.0f} "
                          f"{1e3 / rate:>9.2f}")
    import numpy as np

    n = max(args.batch_sizes) * args.window
    block = np.asarray(split.x0[:n]), np.asarray(split.sparse[:n])
    t0, reps = time.perf_counter(), 0
    while time.perf_counter() - t0 < args.seconds / 2:
        _ = [b.copy() for b in block]
        reps += 1
    mb = sum(b.nbytes for b in block) / 1e6
    print(
        f"memcpy of one batch of {max(args.batch_sizes)} ({mb:.1f} MB): "
        f"{1e3 * (time.perf_counter() - t0) / reps:.2f} ms"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
