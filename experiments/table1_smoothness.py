"""Seed Table 1: BoDiffusion against the three AvatarPoser variants (smoothness and accuracy).

    python -m experiments.table1_smoothness                       # synthetic set, CPU sizes
    python -m experiments.table1_smoothness --budget-s 600        # longer training a model
    python -m experiments.table1_smoothness --data DATA --size paper --budget-s 3600   # AMASS
    python -m experiments.table1_smoothness --checkpoint bodiffusion=runs/official \\
        --checkpoint single_frame=runs/ap          # evaluate trained models instead

Trains (or reuses from the run directory, or takes from --checkpoint) BoDiffusion, AvatarPoser
(single frames: the pose of the last frame of a 41-frame window), AvatarPoser predicting whole
sequences, and AvatarPoser-Large, each for --budget-s seconds (default 180 s: about 13 min for
the four on a 2-core CPU, plus the evaluation), evaluates them on the test split (whole
sequences; BoDiffusion with the official 50-step sampler, W = 41, stride 20) and prints Jitter
[km/s^3], MPJVE [cm/s], MPJPE [cm], MPJRE [deg] and FID (bodiff extractor) beside the
published numbers. Writes table.md and results.json (+ one workdir and eval/metrics.* a
model) to the run directory (default runs/experiments/table1_smoothness).

Expected on the synthetic set after minutes of CPU training (measured with `bodiff demo`,
150 s a model, 40 test clips of 4 s): BoDiffusion MPJPE 10.3 cm with a jitter of 0.15 km/s^3,
at the ground truth's 0.16; AvatarPoser (single frames) 5.5 cm and 0.07 km/s^3 (smoother than
the ground truth). AvatarPoser learns its regression faster; the diffusion model needs far more
training to reach the paper's ordering on accuracy. Use --train-steps N for equal steps rather
than equal time.
"""

from __future__ import annotations

import sys

from bodiff_jax.evaluation import evaluate as E
from bodiff_jax import machine, runs
from bodiff_jax.configs import recipes
from bodiff_jax.evaluation.eval_report import ALL_COLUMNS, write_results
from bodiff_jax.evaluation.metrics import TABLE1_COLUMNS, metrics_markdown
from bodiff_jax.evaluation.published import PUBLISHED_NOTE, PUBLISHED_TABLE1
from experiments import common

NAME = "table1_smoothness"
METHODS = ("bodiffusion", "single_frame", "sequence", "large", "unet")
LABELS = {"bodiffusion": "BoDiffusion", **recipes.AVATARPOSER_LABELS,
          "unet": "BoDiffusion-UNet"}


def _parse_checkpoints(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, path = item.partition("=")
        if not sep or key not in METHODS:
            raise ValueError(f"--checkpoint {item!r}: expected NAME=DIR with NAME one of "
                             f"{', '.join(METHODS)}")
        out[key] = path
    return out


def model_for(key: str, args):
    if key == "bodiffusion":
        return recipes.bodiffusion_model(size=args.size, tiny_test=args.tiny_test)
    if key == "unet":  # the supplementary's A.5 ablation: the DiT replaced by a UNet
        return recipes.unet_model(size=args.size, tiny_test=args.tiny_test)
    return recipes.avatarposer_model(key, size=args.size, tiny_test=args.tiny_test)


def main(argv: list[str] | None = None) -> int:
    machine.retain_freed_memory()  # as `bodiff` does, before JAX starts its threads
    parser = common.base_parser(NAME, __doc__)
    parser.add_argument("--methods", default=",".join(METHODS),
                        help="comma list of methods to run (default: %(default)s)")
    parser.add_argument("--checkpoint", action="append", default=[], metavar="NAME=DIR",
                        help="evaluate a trained model instead of training one (repeatable)")
    args = parser.parse_args(argv)
    try:
        checkpoints = _parse_checkpoints(args.checkpoint)
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        bad = [m for m in methods if m not in METHODS]
        if bad or not methods:
            raise ValueError(f"--methods: unknown {bad}; choose from {', '.join(METHODS)}")
    except ValueError as err:
        parser.error(str(err))
    out = common.run_dir(args, NAME)
    data = common.data_dir(args)
    options = common.eval_options(args)
    extractor = runs.fid_extractor(data, options, progress=not args.quiet)
    from bodiff_jax import models

    results, info = [], {}
    for key in methods:
        label = LABELS[key]
        if key in checkpoints:
            params, cfg, step_dir = E.load_model(checkpoints[key])
            train_info = {"checkpoint": str(step_dir)}
        else:
            cfg = recipes.experiment_config(
                model_for(key, args), name=key, data_root=str(data), budget_s=args.budget_s,
                size=args.size, tiny_test=args.tiny_test, batch_size=args.batch_size,
                lr=args.lr, seed=args.seed,
                train_steps=args.train_steps)
            params, cfg, train_info = runs.train_or_load(cfg, out / key, retrain=args.retrain,
                                                           label=label,
                                                           progress=not args.quiet)
        raw, post = common.evaluate_rows(params, cfg, data, options, label=label, args=args,
                                         extractor=extractor)
        write_results(out / key / "eval", [raw, post], title=f"{label} on test",
                      meta={"data": str(data), "options": options})
        train_info["params"] = models.count_params(params)
        results += [raw, post]
        info[label] = {"overall": raw.overall, "post": post.overall, "train": train_info,
                       "model": type(cfg.model).__name__, "model_config": cfg.model}

    ours = {r.method: r.overall for r in results if r.method.endswith("(raw)")}
    ours_post = {r.method: r.overall for r in results if not r.method.endswith("(raw)")}
    training = runs.simple_table(
        ["Method", "parameters", "train steps", "train s", "final loss"],
        [[label, f"{v['train']['params']:,}", v["train"].get("steps", "-"),
          v["train"].get("seconds") or "-",
          (f"{v['train']['final_loss']:.4f}" if v["train"].get("final_loss") is not None
           else "-")] for label, v in info.items()])
    sections = [
        f"Data: `{data}` (test split, {results[0].overall['num_sequences']} sequences"
        + (f", first {options.max_frames} frames each" if options.max_frames else "") + "); "
        f"BoDiffusion sampler {options.sampler}, {options.steps} steps; sizes: {args.size}"
        + (" (TINY TEST: numbers mean nothing)" if args.tiny_test else "") + ".\n",
        "## Ours, raw\n", metrics_markdown(ours, TABLE1_COLUMNS),
        f"## Ours, the same post-processing for every method "
        f"({runs.post_processing_label(args.smooth)})\n",
        metrics_markdown(ours_post, TABLE1_COLUMNS),
        "## Ours, every metric\n", metrics_markdown({**ours, **ours_post}, ALL_COLUMNS),
        "## Training\n", training,
        "## Published (seed supplementary Table 1, protocol 1 on AMASS)\n",
        runs.published_markdown(PUBLISHED_TABLE1, TABLE1_COLUMNS),
        PUBLISHED_NOTE + "\n",
    ]
    common.write_table(out, title="Table 1: smoothness, BoDiffusion vs AvatarPoser",
                       sections=sections,
                       results={"run": common.describe_run(args, data), "options": options,
                                "methods": info, "published": PUBLISHED_TABLE1})
    return 0


if __name__ == "__main__":
    sys.exit(main())
