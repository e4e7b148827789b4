"""Quickstart: the Python API end to end, in one short script (train, evaluate, sample, export).

    python -m experiments.quickstart                  # ~3 min on a 2-core CPU
    python -m experiments.quickstart --budget-s 600   # a better model
    python -m experiments.quickstart --data DATA      # a prepared AMASS directory

1. the bundled synthetic set (generated and prepared on first use, cached);
2. `train_and_evaluate` of a small BoDiffusion for --budget-s seconds (default 120);
3. `evaluate_split` on the first 10 test sequences (official sampler, 50 steps);
4. `predict_sequence` + `place_prediction` on one test sequence, written as .npz, BVH,
   AMASS-layout .npz and a GIF beside the ground truth.
Writes everything, plus table.md and results.json, to the run directory (default
runs/experiments/quickstart). Its table is the same kind as `bodiff demo`'s, for one model.
"""

from __future__ import annotations

import sys

import jax
import numpy as np

from bodiff_jax.evaluation import evaluate as E
from bodiff_jax.io import export, fileio, viz
from bodiff_jax import machine, runs
from bodiff_jax.geometry import skeleton
from bodiff_jax.configs import recipes
from bodiff_jax.data.splits import open_split
from bodiff_jax.evaluation.eval_report import write_results
from bodiff_jax.inference.sequence import predict_sequence
from bodiff_jax.evaluation.metrics import TABLE1_COLUMNS, metrics_markdown
from bodiff_jax.inference.placement import place_prediction
from bodiff_jax.evaluation.published import PUBLISHED_TABLE1
from experiments import common

NAME = "quickstart"


def main(argv: list[str] | None = None) -> int:
    machine.retain_freed_memory()  # as `bodiff` does, before JAX starts its threads
    parser = common.base_parser(NAME, __doc__)
    parser.set_defaults(budget_s=120.0, max_sequences=10)
    args = parser.parse_args(argv)
    out = common.run_dir(args, NAME)
    data = common.data_dir(args)  # 1. data

    # 2. train (or reuse the model of an earlier run in the run directory)
    model = recipes.bodiffusion_model(size=args.size, tiny_test=args.tiny_test)
    config = recipes.experiment_config(model, name="quickstart", data_root=args.data,
                                      budget_s=args.budget_s, size=args.size,
                                      tiny_test=args.tiny_test, seed=args.seed,
                                      train_steps=args.train_steps)
    params, config, train_info = runs.train_or_load(config, out / "bodiffusion",
                                                      retrain=args.retrain,
                                                      progress=not args.quiet)

    # 3. evaluate
    options = common.eval_options(args)
    extractor = runs.fid_extractor(data, options, progress=not args.quiet)
    test = open_split(data, "test")
    result = E.evaluate_split(E.make_predictor(params, config, options), test,
                              method="BoDiffusion", options=options, fid_extractor=extractor,
                              progress=not args.quiet)
    write_results(out / "eval", [result], title="quickstart: BoDiffusion on test",
                    meta={"data": str(data), "options": options})

    # 4. one sequence: predict, place, export
    seq = test.sequence(0)
    frames = options.max_frames or len(seq["sparse"])
    sparse = np.asarray(seq["sparse"][:frames])
    rot6d = predict_sequence(params, config, sparse, jax.random.key(args.seed),
                               steps=options.steps)
    placed = place_prediction(np.asarray(rot6d), sparse)  # FK + head alignment
    offsets = skeleton.default_rest_offsets()
    files = {
        "npz": fileio.write_npz(out / "sample.npz", placed),
        "bvh": export.write_bvh(out / "sample.bvh", placed["local_rotmats"], offsets,
                                placed["trans"], fps=60.0, z_up_to_y_up=True),
        "amass_npz": export.write_amass_npz(out / "sample_amass.npz", placed["pose_aa"],
                                            placed["trans"], fps=60.0),
        "gif": viz.animate_skeletons(
            [np.asarray(seq["positions"][:frames]), placed["positions"]],
            ["ground truth", "BoDiffusion"], out / "sample.gif", fps=30.0,
            max_frames=4 if args.tiny_test else 150, dpi=50 if args.tiny_test else 70),
    }
    sections = [
        f"Data `{data}`, test split, {result.overall['num_sequences']} sequences"
        + (f" (first {options.max_frames} frames)" if options.max_frames else "")
        + f"; trained {train_info['steps']} steps"
        + (" (TINY TEST: numbers mean nothing)" if args.tiny_test else "") + ".\n",
        metrics_markdown({"BoDiffusion (ours)": result.overall}, TABLE1_COLUMNS),
        runs.published_markdown({"BoDiffusion": PUBLISHED_TABLE1["BoDiffusion"]},
                                  TABLE1_COLUMNS),
        "Files: " + ", ".join(f"{k} `{v}`" for k, v in files.items()) + "\n",
    ]
    common.write_table(out, title="Quickstart", sections=sections,
                       results={"run": common.describe_run(args, data), "train": train_info,
                                "overall": result.overall,
                                "files": {k: str(v) for k, v in files.items()}})
    return 0


if __name__ == "__main__":
    sys.exit(main())
