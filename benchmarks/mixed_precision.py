"""Mixed precision in training: the loss curve and step time of compute_dtype bfloat16 against
float32 at equal steps, same seed, same data (the bundled synthetic set).

    python benchmarks/mixed_precision.py                 # demo-size DiT (160 x 2), 300 steps
    python benchmarks/mixed_precision.py --steps 100 --width 64

Each dtype trains in its own temporary workdir with `train_and_evaluate`; prints the machine,
the training loss (mean over each log interval) side by side, the validation loss of the
final weights, and the steps/s of each run (compilation excluded).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from bodiff_jax.machine import describe, load_average


def run(dtype: str, args, workdir: Path) -> list[dict]:
    from bodiff_jax.config import DataConfig, ExperimentConfig, TrainConfig
    from bodiff_jax.diffusion.schedule import DiffusionConfig
    from bodiff_jax.models import DiTConfig
    from bodiff_jax.training.train import train_and_evaluate

    cfg = ExperimentConfig(
        name=f"mp-{dtype}", model=DiTConfig(width=args.width, depth=args.depth, heads=4),
        diffusion=DiffusionConfig(predict="x0"), data=DataConfig(window=41),
        train=TrainConfig(lr=1e-3, lr_scale_by_devices=False, batch_size=args.batch,
                          ema_decay=0.99, warmup_steps=args.steps // 10,
                          lr_schedule="cosine", grad_clip=1.0, num_steps=args.steps,
                          log_every=args.log_every, eval_every=args.steps, ckpt_every=0,
                          keep_checkpoints=1, val_batches=4, progress_bar=False,
                          compute_dtype=dtype))
    train_and_evaluate(cfg, workdir)
    return [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--log-every", type=int, default=25)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--depth", type=int, default=2)
    args = parser.parse_args(argv)
    print(f"machine: {describe()}")
    curves = {}
    with tempfile.TemporaryDirectory() as tmp:
        for dtype in ("float32", "bfloat16"):
            curves[dtype] = run(dtype, args, Path(tmp) / dtype)
            print(f"  {dtype} done, load {load_average():.1f}", flush=True)
    train = {d: {r["step"]: r for r in c if "loss" in r} for d, c in curves.items()}
    print(f"\nDiT {args.width} x {args.depth}, batch {args.batch}, x0 prediction, "
          f"{args.steps} steps, same seed")
    print(f"{'step':>6} {'loss f32':>10} {'loss bf16':>10} {'bf16/f32':>9}")
    for step in sorted(train["float32"]):
        a, b = train["float32"][step]["loss"], train["bfloat16"].get(step, {}).get("loss")
        if b is not None:
            print(f"{step:>6} {a:>10.5f} {b:>10.5f} {b / a:>9.3f}")
    for d, c in curves.items():
        val = [r for r in c if "val/loss" in r]
        rates = [r["steps_per_s"] for r in c if "steps_per_s" in r][1:]  # first: compile
        rate = sorted(rates)[len(rates) // 2] if rates else float("nan")
        print(f"{d}: final val loss {val[-1]['val/loss'] if val else float('nan'):.5f}, "
              f"val_ema {val[-1]['val_ema/loss'] if val else float('nan'):.5f}, "
              f"median {rate:.2f} steps/s")
    print(f"load average at the end: {load_average():.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
