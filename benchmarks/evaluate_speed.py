"""Evaluation speed: the per-sequence path against the batched one, in one process.

    python benchmarks/evaluate_speed.py --checkpoint runs/tiny            # synthetic test split
    python benchmarks/evaluate_speed.py --checkpoint runs/tiny --steps 10 --no-fit --rounds 2

Runs `evaluate.evaluate_split` of a trained checkpoint (or, without --checkpoint, a randomly
initialised demo-size DiT: timings only, its metrics mean nothing and its tracker fit is
chaotic) on a prepared split, alternately with EvalOptions(batched=False) (one
`predict_sequence` call a sequence: the old path) and batched=True
(`batch_inference.predict_sequences`), `--rounds` times each, A/B interleaved. Every run starts
with `jax.clear_caches()`, so each pays its compiles as a fresh `bodiff evaluate` does: the
times are end to end (prediction, placement, metrics; FID off, the same for both). Prints both
times, their ratio (min over rounds), the largest metric difference between the paths, and
the tracker fit's share of the batched evaluation (its time against a batched run without
the fit, also cold), after the machine line.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax

from bodiff_jax.evaluation import evaluate as E
from bodiff_jax import models
from bodiff_jax.configs import recipes
from bodiff_jax.data.splits import open_split
from bodiff_jax.machine import describe, retain_freed_memory
from bodiff_jax.evaluation.metrics import METRIC_KEYS


def _model(checkpoint):
    if checkpoint:
        params, cfg, _ = E.load_model(checkpoint)
        return params, cfg, f"checkpoint {checkpoint}"
    cfg = recipes.experiment_config(recipes.bodiffusion_model(), name="random", data_root=None,
                                    budget_s=None)
    return models.init_params(jax.random.key(0), cfg.model), cfg, "random-init demo DiT"


def _timed(fn):
    jax.clear_caches()
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--data", default=None, help="prepared data dir (default: synthetic set)")
    p.add_argument("--split", default="test")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--sampler", default="official")
    p.add_argument("--no-fit", action="store_true", help="without the tracker fit")
    p.add_argument("--smooth", type=float, default=1.0, help="smoothing sigma (0: off)")
    p.add_argument("--max-sequences", type=int, default=None)
    p.add_argument("--rounds", type=int, default=1)
    args = p.parse_args(argv)
    retain_freed_memory()
    params, cfg, label = _model(args.checkpoint)
    split = open_split(E.resolve_data_dir(args.data, progress=False), args.split)
    options = E.EvalOptions(steps=args.steps, sampler=args.sampler,
                            fit_trackers=not args.no_fit, smooth_sigma=args.smooth,
                            max_sequences=args.max_sequences, fid=False)
    count = len(split) if args.max_sequences is None else min(len(split), args.max_sequences)
    frames = sum(len(split.sequence(i)["sparse"]) for i in range(count))
    print(f"machine: {describe()}")
    print(f"model: {label} ({models.display_name(cfg.model)}); {args.split}: {count} sequences, "
          f"{frames} frames; sampler {args.sampler} {args.steps} steps, smooth "
          f"{args.smooth}, tracker fit {'off' if args.no_fit else 'on'}; "
          f"{len(jax.local_devices())} local device(s)")
    times = {"per-sequence": [], "batched": []}
    results = {}
    for _ in range(args.rounds):
        for name, batched in (("per-sequence", False), ("batched", True)):
            opts = dataclasses.replace(options, batched=batched)
            seconds, res = _timed(lambda o=opts: E.evaluate_split(
                E.make_predictor(params, cfg, o), split, options=o, progress=False))
            times[name].append(seconds)
            results[name] = res
            print(f"  {name:13s} {seconds:8.2f} s  ({frames / seconds:8.1f} frames/s)  "
                  f"MPJPE {res.overall['mpjpe_cm']:.6f} cm", flush=True)
    old, new = min(times["per-sequence"]), min(times["batched"])
    diff = max(abs(results["per-sequence"].overall[k] - results["batched"].overall[k])
               for k in METRIC_KEYS if k in results["batched"].overall)
    print(f"evaluate end to end: per-sequence {old:.2f} s, batched {new:.2f} s: "
          f"{old / new:.2f}x; largest overall metric difference {diff:.2e}")

    if not args.no_fit:  # the fit's share: the batched evaluation without it, also cold
        opts = dataclasses.replace(options, batched=True, fit_trackers=False)
        without, _ = _timed(lambda: E.evaluate_split(E.make_predictor(params, cfg, opts), split,
                                                     options=opts, progress=False))
        print(f"batched without the tracker fit {without:.2f} s: the fit costs "
              f"{new - without:.2f} s, {100 * (new - without) / new:.1f}% of the evaluation")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
