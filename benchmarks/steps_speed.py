"""Frames per second at equal accuracy: fewer steps, or DPM-Solver++(2M), against the official
50-step sampler, in one process.

    python benchmarks/steps_speed.py --checkpoint runs/tiny
    python benchmarks/steps_speed.py --checkpoint runs/tiny --max-sequences 10 --rounds 3

For a trained checkpoint on a prepared split (default: the synthetic test split): the
accuracy of every configuration (sampler official at 50 steps, the reference; official and
dpmpp2m at --steps) by the batched evaluation with the same seed (smoothing and tracker fit
as `bodiff evaluate` applies them to models trained here, unless --raw), then the sampling
throughput of each (frames/s of `batch_inference.sample_sequences` on the split, compiled
beforehand, configurations interleaved round by round, min over rounds). A configuration is
"equally accurate" when its MPJPE is within 0.05 cm of the reference's; the line at the end
names the fastest one and its speed-up over the official 50 steps. The machine line first.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax

from bodiff_jax.inference import batch as bi
from bodiff_jax.evaluation import evaluate as E
from bodiff_jax.data.splits import open_split
from bodiff_jax.inference.sequence import default_stride
from bodiff_jax.machine import describe, retain_freed_memory
from bodiff_jax.evaluation.sampling_steps import TOLERANCE_CM


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", default=None)
    p.add_argument("--split", default="test")
    p.add_argument("--steps", type=int, nargs="+", default=[5, 10, 20])
    p.add_argument("--max-sequences", type=int, default=None)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--raw", action="store_true", help="no smoothing, no tracker fit")
    args = p.parse_args(argv)
    retain_freed_memory()
    params, cfg, _ = E.load_model(args.checkpoint)
    split = open_split(E.resolve_data_dir(args.data, progress=False), args.split)
    count = len(split) if args.max_sequences is None else min(len(split), args.max_sequences)
    sparses = [split.sequence(i)["sparse"] for i in range(count)]
    frames = sum(len(s) for s in sparses)
    base = E.EvalOptions(fid=False, max_sequences=count, smooth_sigma=0.0 if args.raw else 1.0,
                         fit_trackers=not args.raw)
    configs = [("official", 50)] + [(s, n) for s in ("official", "dpmpp2m") for n in args.steps
                                     if (s, n) != ("official", 50)]
    print(f"machine: {describe()}")
    print(f"checkpoint {args.checkpoint}; {args.split}: {count} sequences, {frames} frames; "
          f"smoothing and tracker fit {'off' if args.raw else 'on'}")
    mpjpe = {}
    for sampler, steps in configs:
        opts = dataclasses.replace(base, sampler=sampler, steps=steps)
        res = E.evaluate_split(E.make_predictor(params, cfg, opts), split, options=opts,
                               progress=False)
        mpjpe[(sampler, steps)] = res.overall["mpjpe_cm"]
    keys = [jax.random.fold_in(jax.random.key(0), i) for i in range(count)]
    stride = default_stride(cfg.model.window)

    def sample(sampler, steps):
        return bi.sample_sequences(params, cfg.model, sparses, keys, steps=steps, stride=stride,
                                   sampler=sampler, diffusion_config=cfg.diffusion)

    for c in configs:  # compile every configuration first: throughput, not compile time
        sample(*c)
    times = {c: [] for c in configs}
    for _ in range(args.rounds):
        for c in configs:
            t0 = time.perf_counter()
            sample(*c)
            times[c].append(time.perf_counter() - t0)
    ref = configs[0]
    ref_fps = frames / min(times[ref])
    print(f"{'sampler':>9s} {'steps':>5s} {'MPJPE cm':>9s} {'frames/s':>9s} {'vs official 50':>15s}")
    best = ref
    for c in configs:
        fps = frames / min(times[c])
        equal = mpjpe[c] <= mpjpe[ref] + TOLERANCE_CM
        print(f"{c[0]:>9s} {c[1]:5d} {mpjpe[c]:9.4f} {fps:9.1f} {fps / ref_fps:14.2f}x"
              + ("" if equal else "  (less accurate)"))
        if equal and min(times[c]) < min(times[best]):
            best = c
    print(f"fastest at equal accuracy (MPJPE within {TOLERANCE_CM} cm of official 50 steps): "
          f"{best[0]} {best[1]} steps, {frames / min(times[best]):.1f} frames/s, "
          f"{ref_fps and (frames / min(times[best])) / ref_fps:.2f}x the official 50-step "
          f"sampler ({ref_fps:.1f} frames/s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
