"""Held-out motion family: how far the demo's two models generalise to motion they never saw.

    python -m experiments.heldout_family [--family sit_stand] [--old-data DIR]
        [--bodiff-steps 400] [--avatarposer-steps 1200]

Trains the demo's two CPU models (BoDiffusion, DiT 2 x 160 predicting x0; AvatarPoser single
frame) on the synthetic set of generator version 2 with one family (default ``sit_stand``)
kept out of training entirely, and evaluates both on the usual test split (the families they
saw) and on the ``heldout`` split (40 clips that contain the family); with --old-data, the
same two models trained on an older prepared synthetic set (generator version 1: gait, run,
crouch, reach, wave, jump; it has no sitting, kneeling or lunges) are evaluated on that set's
own test split, on the new test split and on the same heldout split. The figure to shrink is
the gap between test and heldout.

Each model trains a fixed number of steps (not a time budget: the result should not depend on
the load of a shared machine); the defaults (400 / 1200) are about a third of what `bodiff
demo` reaches in its 150 s a model on an idle 2-core CPU (chosen so that the whole run fits
in an hour on a heavily shared one). Evaluation as in the demo: the first 240 frames of every
clip, official sampler, 50 steps, no FID. The old set: the prepared folder of an older
checkout's default set (`bodiff prepare` there with no --amass-root), e.g.
``~/.cache/bodiff_jax/prepared/synthetic_v1``.

Load: 4 trainings (2 without --old-data) and 10 evaluations of 40 clips (6 without). Measured
with --bodiff-steps 250 --avatarposer-steps 750 on 2 cores of an AMD EPYC shared at a load
average of about 20: 30 min wall for the new set alone (peak RSS 1.6 GB), the old set's part
about as long again. Writes table.md and results.json to the run
directory (default runs/experiments/heldout_family).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from bodiff_jax import runs
from bodiff_jax.configs import recipes
from bodiff_jax.data import synthetic
from experiments import common

NAME = "heldout_family"
METRICS = ("mpjpe_cm", "mpjre_deg", "jitter_km_s3")


def _train(args, out: Path, data: Path, tag: str) -> dict:
    models = {}
    for key, label, model, steps in (
        ("bodiffusion", "BoDiffusion", recipes.bodiffusion_model(tiny_test=args.tiny_test),
         args.bodiff_steps),
        ("avatarposer", "AvatarPoser",
         recipes.avatarposer_model("single_frame", tiny_test=args.tiny_test), args.avatarposer_steps),
    ):  # fmt: skip
        cfg = recipes.experiment_config(model, name=f"{NAME}_{tag}_{key}", data_root=str(data),
                                       budget_s=None, tiny_test=args.tiny_test, seed=args.seed,
                                       train_steps=steps)
        params, cfg, info = runs.train_or_load(cfg, out / tag / key, retrain=args.retrain,
                                                 label=f"{label} ({tag} set)",
                                                 progress=not args.quiet)
        models[label] = (params, cfg, info)
    return models


def main(argv: list[str] | None = None) -> int:
    parser = common.base_parser(NAME, __doc__)
    parser.add_argument("--family", default="sit_stand", choices=synthetic.HELDOUT_FAMILIES,
                        help="the family held out of training (default %(default)s)")
    parser.add_argument("--old-data", default=None, metavar="DIR",
                        help="a prepared older synthetic set to compare with (optional)")
    parser.add_argument("--bodiff-steps", type=int, default=400, metavar="N")
    parser.add_argument("--avatarposer-steps", type=int, default=1200, metavar="N")
    parser.set_defaults(max_frames=240, no_fid=True)
    args = parser.parse_args(argv)
    out = common.run_dir(args, NAME)
    from bodiff_jax.data.heldout import prepare_heldout_default

    if args.tiny_test:
        config = synthetic.SyntheticConfig(min_seconds=2.0, max_seconds=2.5)
        new = prepare_heldout_default(args.family, num_train=3, num_test=1, num_heldout=1,
                                      config=config, root=out / "tiny_raw",
                                      out_dir=out / "tiny_prepared", progress=not args.quiet)
    else:
        new = prepare_heldout_default(args.family, progress=not args.quiet)
    options = common.eval_options(args)
    if not args.tiny_test:
        options = dataclasses.replace(options, fid=False)
    sets = [("new", new, [("test", new, "test"), ("heldout", new, "heldout")])]
    if args.old_data:
        old = Path(args.old_data).expanduser()
        sets.insert(0, ("old", old, [("old test", old, "test"), ("test", new, "test"),
                                     ("heldout", new, "heldout")]))
    rows, results = [], {}
    for tag, data, evals in sets:
        for label, (params, cfg, info) in _train(args, out, data, tag).items():
            res = {"train": info}
            for name, where, split in evals:
                r = runs.evaluate_model(params, cfg, where, options, method=label,
                                          split=split, progress=not args.quiet)
                res[name] = {k: r.overall[k] for k in (*METRICS, "num_sequences")}
                runs.say(f"[{tag}] {label} on {name}: MPJPE {r.overall['mpjpe_cm']:.2f} cm, "
                           f"MPJRE {r.overall['mpjre_deg']:.2f} deg", args)
            gap = {k: res["heldout"][k] - res["test"][k] for k in METRICS}
            res["gap_heldout_minus_test"] = gap
            results[f"{tag}/{label}"] = res
            old_test = res.get("old test", {})
            rows.append([f"{label}, {tag} set ({info['steps']} steps)",
                         runs.fmt(old_test.get("mpjpe_cm")) if old_test else "",
                         runs.fmt(res["test"]["mpjpe_cm"]), runs.fmt(res["heldout"]["mpjpe_cm"]),
                         runs.fmt(gap["mpjpe_cm"]), runs.fmt(res["test"]["mpjre_deg"]),
                         runs.fmt(res["heldout"]["mpjre_deg"]), runs.fmt(gap["mpjre_deg"])])
    headers = ["model, training set", "MPJPE own test [cm] (old set)", "MPJPE test [cm]",
               f"MPJPE heldout {args.family} [cm]", "gap [cm]", "MPJRE test [deg]",
               "MPJRE heldout [deg]", "gap [deg]"]
    crop = f"first {options.max_frames} frames of each clip" if options.max_frames else "whole clips"
    sections = [
        f"Held-out family `{args.family}` (never in training); test = the new set's test split, "
        f"heldout = its `heldout` split ({crop}; BoDiffusion: {options.sampler} sampler, "
        f"{options.steps} steps). Machine: {runs.machine_info()}."
        + (" (TINY TEST: numbers mean nothing)" if args.tiny_test else ""),
        runs.simple_table(headers, rows),
    ]
    common.write_table(out, title=f"Held-out family: {args.family}", sections=sections,
                       results={"run": common.describe_run(args, new), "family": args.family,
                                "models": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
