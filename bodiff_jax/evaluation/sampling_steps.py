"""How many sampling steps a trained model needs: a measured steps / accuracy curve.

    curve = steps_curve(params, config, split)          # {steps: overall metrics}
    fewest_steps(curve)                                  # the fewest within 0.05 cm of 50
    record = measure_default_steps("runs/tiny")          # ... and stored with the checkpoint
    default_steps_for(step_dir)                          # what commands then sample with

`measure_default_steps` evaluates the checkpoint on a split at CURVE_STEPS (5, 10, 20, 50) with
the batched evaluation (`evaluate.evaluate_split`, the same seed at every step count) and
writes `<step>/sampling_steps.json` (`checkpoint.write_sampling_steps`): the curve, the
reference (50 steps), the tolerance (0.05 cm MPJPE) and `default_steps`, the fewest steps
whose MPJPE is within the tolerance of the reference's. `bodiff evaluate` and `bodiff sample`
use it when --steps is not given; official weights, and checkpoints with no curve, keep the
official 50.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from bodiff_jax.training import checkpoint as ckpt_lib
from bodiff_jax.evaluation import evaluate as E
from bodiff_jax import models
from bodiff_jax.data.splits import open_split

__all__ = ["CURVE_STEPS", "OFFICIAL_STEPS", "TOLERANCE_CM", "default_steps_for",
           "fewest_steps", "measure_default_steps", "steps_curve"]

CURVE_STEPS: tuple[int, ...] = (5, 10, 20, 50)
OFFICIAL_STEPS = 50  # the official test script's, and the reference of the curve
TOLERANCE_CM = 0.05  # MPJPE within this of the reference counts as equally accurate


def steps_curve(params, config, split, *, steps: Sequence[int] = CURVE_STEPS,
                options: E.EvalOptions = E.EvalOptions(fid=False), body_model=None,
                progress: bool = False) -> dict[int, dict[str, Any]]:
    """{steps: overall metrics (+ "seconds")} of `evaluate_split` at every step count, the
    other options (sampler, smoothing, fit, seed, crops) as in `options`."""
    curve = {}
    for n in sorted({int(s) for s in steps}):
        opts = dataclasses.replace(options, steps=n, fid=False)
        t0 = time.monotonic()
        res = E.evaluate_split(E.make_predictor(params, config, opts,
                                                rest_offsets=E._rest_offsets(body_model)),
                               split, method=f"{n} steps", options=opts,
                               body_model=body_model, progress=progress)
        curve[n] = {**res.overall, "seconds": round(time.monotonic() - t0, 2)}
    return curve


def fewest_steps(curve: Mapping[int, Mapping[str, float]], *, reference: int = OFFICIAL_STEPS,
                 tolerance_cm: float = TOLERANCE_CM, metric: str = "mpjpe_cm") -> int:
    """The fewest steps of `curve` whose `metric` is at most the reference's + tolerance."""
    curve = {int(k): v for k, v in curve.items()}
    if reference not in curve:
        raise ValueError(f"the curve has no {reference}-step point (has {sorted(curve)})")
    bound = float(curve[reference][metric]) + tolerance_cm
    return min(n for n, m in curve.items() if float(m[metric]) <= bound)


def measure_default_steps(checkpoint: str | os.PathLike, data_dir=None, split: str = "test",
                          *, steps: Sequence[int] = CURVE_STEPS,
                          options: E.EvalOptions = E.EvalOptions(fid=False),
                          body_model: str | os.PathLike = "default", use_ema: bool = True,
                          write: bool = True, progress: bool = False) -> dict[str, Any]:
    """The steps curve of a training checkpoint and its default steps, written to the step
    folder (write=True). Returns the record."""
    if Path(checkpoint).is_file():
        raise ValueError(f"{checkpoint}: official weights keep the official {OFFICIAL_STEPS} "
                         "steps; the curve is for checkpoints trained here")
    params, cfg, step_dir = E.load_model(checkpoint, use_ema=use_ema)
    if not models.is_denoiser(cfg.model):
        raise ValueError(f"{checkpoint}: {models.display_name(cfg.model)} does not sample")
    if OFFICIAL_STEPS not in steps:
        steps = tuple(steps) + (OFFICIAL_STEPS,)
    data = E.resolve_data_dir(data_dir, progress=progress)
    test = open_split(data, split)
    curve = steps_curve(params, cfg, test, steps=steps, options=options,
                        body_model=None if body_model == "default" else body_model,
                        progress=progress)
    record = {"default_steps": fewest_steps(curve), "reference_steps": OFFICIAL_STEPS,
              "tolerance_cm": TOLERANCE_CM, "metric": "mpjpe_cm", "sampler": options.sampler,
              "smooth_sigma": options.smooth_sigma, "fit_trackers": options.fit_trackers,
              "data": str(data), "split": split, "seed": options.seed,
              "curve": {str(k): v for k, v in curve.items()}}
    if write:
        record["path"] = str(ckpt_lib.write_sampling_steps(step_dir, record))
    return record


def default_steps_for(source: str | os.PathLike, kind: str = "training") -> int:
    """The steps a command samples with when not told: a training checkpoint's measured
    default (sampling_steps.json in its step folder), else the official 50."""
    if kind == "official":
        return OFFICIAL_STEPS
    record = ckpt_lib.read_sampling_steps(source)
    return int(record["default_steps"]) if record else OFFICIAL_STEPS
