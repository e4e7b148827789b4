"""Seed Table 2: the window size W of BoDiffusion (1, 21, 41, 81 frames).

    python -m experiments.table2_window                        # synthetic set, CPU sizes
    python -m experiments.table2_window --windows 21,41 --budget-s 600
    python -m experiments.table2_window --data DATA --size paper --budget-s 3600

Trains one BoDiffusion a window size (data windows and model window W; or reuses the one in
the run directory) for --budget-s seconds each (default 180 s: about 12 min for the four on a
2-core CPU, plus the evaluation; equal wall time, so W = 1 gets many more, cheaper steps than
W = 81: --train-steps N trains each for N steps instead), samples the test split with the official 50-step sampler and
a stride of half a window (20 at W = 41, the paper's; 1 at W = 1, i.e. every frame its own
window), and prints Jitter, MPJVE, MPJPE, MPJRE (and FID) a window beside the published
ablation. Writes table.md and results.json to the run directory (default
runs/experiments/table2_window).

Expected: W = 1 jitters by far the most (each frame is sampled on its own); the longer windows
are smoother. On the synthetic set and minutes of training the ordering, not the values, is
what to compare.
"""

from __future__ import annotations

import sys

from bodiff_jax import machine, models, runs
from bodiff_jax.configs import recipes
from bodiff_jax.evaluation.eval_report import write_results
from bodiff_jax.inference.sequence import default_stride
from bodiff_jax.evaluation.metrics import TABLE1_COLUMNS, metrics_markdown
from bodiff_jax.evaluation.published import PUBLISHED_NOTE, PUBLISHED_TABLE2
from experiments import common

NAME = "table2_window"
WINDOWS = (1, 21, 41, 81)
COLUMNS = ("jitter_km_s3", "mpjve_cm_s", "mpjpe_cm", "mpjre_deg")


def main(argv: list[str] | None = None) -> int:
    machine.retain_freed_memory()  # as `bodiff` does, before JAX starts its threads
    parser = common.base_parser(NAME, __doc__)
    parser.add_argument("--windows", default=",".join(map(str, WINDOWS)),
                        help="comma list of window sizes W (default: %(default)s)")
    args = parser.parse_args(argv)
    try:
        windows = [int(w) for w in args.windows.split(",") if w.strip()]
        if not windows or min(windows) < 1:
            raise ValueError
    except ValueError:
        parser.error(f"--windows {args.windows!r}: expected a comma list of positive integers")
    out = common.run_dir(args, NAME)
    data = common.data_dir(args)
    options = common.eval_options(args)
    extractor = runs.fid_extractor(data, options, progress=not args.quiet)

    results, info = [], {}
    for w in windows:
        label = f"W = {w}"
        model = recipes.bodiffusion_model(size=args.size, window=w, tiny_test=args.tiny_test)
        cfg = recipes.experiment_config(model, name=f"bodiffusion_w{w}", data_root=str(data),
                                       budget_s=args.budget_s, size=args.size,
                                       tiny_test=args.tiny_test, batch_size=args.batch_size,
                                       lr=args.lr, seed=args.seed,
                                       train_steps=args.train_steps)
        params, cfg, train_info = runs.train_or_load(cfg, out / f"w{w}", retrain=args.retrain,
                                                       label=f"BoDiffusion {label}",
                                                       progress=not args.quiet)
        raw, post = common.evaluate_rows(params, cfg, data, options, label=label, args=args,
                                         extractor=extractor)
        write_results(out / f"w{w}" / "eval", [raw, post], title=f"BoDiffusion {label}",
                      meta={"data": str(data), "options": options, "window": w})
        train_info["params"] = models.count_params(params)
        results += [raw, post]
        info[label] = {"window": w, "stride": default_stride(w), "overall": raw.overall,
                       "post": post.overall, "train": train_info, "model_config": cfg.model}

    ours = {r.method.removesuffix(" (raw)"): r.overall for r in results
            if r.method.endswith("(raw)")}
    ours_post = {r.method: r.overall for r in results if not r.method.endswith("(raw)")}
    published = {f"W = {w}": v for w, v in PUBLISHED_TABLE2.items()}
    training = runs.simple_table(
        ["Window", "stride", "train steps", "train s", "final loss"],
        [[label, v["stride"], v["train"].get("steps", "-"), v["train"].get("seconds") or "-",
          runs.fmt(v["train"].get("final_loss"), 4)] for label, v in info.items()])
    sections = [
        f"Data: `{data}` (test split, {results[0].overall['num_sequences']} sequences"
        + (f", first {options.max_frames} frames each" if options.max_frames else "") + "); "
        f"sampler {options.sampler}, {options.steps} steps; sizes: {args.size}"
        + (" (TINY TEST: numbers mean nothing)" if args.tiny_test else "") + ".\n",
        "## Ours, raw\n", metrics_markdown(ours, TABLE1_COLUMNS, method_header="Window"),
        f"## Ours, post-processed ({runs.post_processing_label(args.smooth)})\n",
        metrics_markdown(ours_post, TABLE1_COLUMNS, method_header="Window"),
        "## Training\n", training,
        "## Published (seed supplementary Table 2, protocol 1 on AMASS)\n",
        runs.published_markdown(published, COLUMNS, header="Window"),
        PUBLISHED_NOTE + "\n",
    ]
    common.write_table(out, title="Table 2: window size W", sections=sections,
                       results={"run": common.describe_run(args, data), "options": options,
                                "windows": info, "published": PUBLISHED_TABLE2})
    return 0


if __name__ == "__main__":
    sys.exit(main())
