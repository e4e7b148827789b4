"""Held-out motion family: how far the demo's two models generalise to motion they never saw.

    python -m experiments.heldout_family [--family sit_stand] [--old-data DIR]
        [--bodiff-steps 400] [--avatarposer-steps 1200] [--budget-s S] [--augment]

Trains the demo's two CPU models (BoDiffusion, DiT 2 x 160 predicting x0; AvatarPoser single
frame) on the synthetic set of generator version 2 with one family (default ``sit_stand``)
kept out of training entirely, and evaluates both on the usual test split (the families they
saw) and on the ``heldout`` split (40 clips that contain the family); with --old-data, the
same two models trained on an older prepared synthetic set (generator version 1: gait, run,
crouch, reach, wave, jump; it has no sitting, kneeling or lunges) are evaluated on that set's
own test split, on the new test split and on the same heldout split; with --augment, the two
models are also trained on the new set with the recipe's window augmentation
(`recipes.RECIPE_AUGMENT`: random yaw, mirror 0.5, time stretch 0.8-1.25, tracker noise
5 mm / 1 deg, dropouts in a tenth of the windows) and evaluated on the same two splits. The
figure to shrink is the gap between test and heldout.

By default each model trains a fixed number of steps (the result should not depend on the
load of a shared machine); the defaults (400 / 1200) are about a third of what `bodiff demo`
reaches in its 150 s a model on an idle 2-core CPU. --budget-s S trains each model for S
seconds of training time instead (the clock starts after the first step has compiled; the
lr schedule is laid over the steps that fit), for an idle machine; those models live in
their own workdirs (``<key>_<S>s``), so step-trained ones are not reused for them. Evaluation
as in the demo: the first 240 frames of every clip, official sampler, 50 steps, no FID. The
old set: the prepared folder of an older checkout's default set (`bodiff prepare` there with
no --amass-root), e.g. ``~/.cache/bodiff_jax/prepared/synthetic_v1``.

Load: 2 trainings a set (old, new, new + augmentation) and 2 or 3 evaluations of 40 clips a
model. Measured with --bodiff-steps 250 --avatarposer-steps 750 on 2 cores of an AMD EPYC
shared at a load average of about 20: 30 min wall for the new set alone (peak RSS 1.6 GB),
the old set's part about as long again. Writes table.md (the table of docs/synthetic_data.md,
"held-out-family gap") and results.json to the run directory (default
runs/experiments/heldout_family).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from bodiff_jax import machine, runs
from bodiff_jax.configs import recipes
from bodiff_jax.data.synthetic import motion_set as synthetic
from bodiff_jax.inference.smoothing import DEFAULT_SIGMA as DEFAULT_SMOOTH_SIGMA
from experiments import common

NAME = "heldout_family"
METRICS = ("mpjpe_cm", "mpjre_deg", "jitter_km_s3")


# (key, label) of the two models, in the table's order
MODELS = (("avatarposer", "AvatarPoser"), ("bodiffusion", "BoDiffusion"))
# training set tag -> (label in the table, augmented)
SETS = {"old": ("old set", False), "new": ("new set", False),
        "new_aug": ("new set + augmentation", True)}
HEADERS = ["model, training set", "MPJPE own test (v1) [cm]", "MPJPE test [cm]",
           "MPJPE heldout [cm]", "gap [cm]", "MPJRE test [deg]", "MPJRE heldout [deg]",
           "gap [deg]"]


def _train(args, out: Path, data: Path, tag: str) -> dict:
    """label -> (EMA params, config, info) of the two models trained on `data` (set `tag`)."""
    augment = SETS[tag][1]
    models = {}
    for key, label in MODELS:
        if key == "bodiffusion":
            model, steps = recipes.bodiffusion_model(tiny_test=args.tiny_test), args.bodiff_steps
        else:
            model = recipes.avatarposer_model("single_frame", tiny_test=args.tiny_test)
            steps = args.avatarposer_steps
        budget = args.budget_s
        cfg = recipes.experiment_config(model, name=f"{NAME}_{tag}_{key}", data_root=str(data),
                                        budget_s=budget, tiny_test=args.tiny_test,
                                        seed=args.seed, train_steps=None if budget else steps,
                                        augment=augment)
        workdir = out / tag / (key if budget is None else f"{key}_{budget:g}s")
        params, cfg, info = runs.train_or_load(cfg, workdir, retrain=args.retrain,
                                               label=f"{label} ({SETS[tag][0]})",
                                               progress=not args.quiet)
        info = {**info, "budget_s": budget, "augment": dataclasses.asdict(cfg.data.augment)}
        models[label] = (params, cfg, info)
    return models


def _row(label: str, tag: str, info: dict, res: dict) -> list[str]:
    how = (f"{info['steps']} steps" if info.get("budget_s") is None
           else f"{info['budget_s']:g} s, {info['steps']} steps")
    gap = res["gap_heldout_minus_test"]
    old_test = res.get("old test")
    return [f"{label}, {SETS[tag][0]} ({how})",
            runs.fmt(old_test["mpjpe_cm"]) if old_test else "",
            runs.fmt(res["test"]["mpjpe_cm"]), runs.fmt(res["heldout"]["mpjpe_cm"]),
            runs.fmt(gap["mpjpe_cm"]), runs.fmt(res["test"]["mpjre_deg"]),
            runs.fmt(res["heldout"]["mpjre_deg"]), runs.fmt(gap["mpjre_deg"])]


def main(argv: list[str] | None = None) -> int:
    machine.retain_freed_memory()  # as `bodiff` does, before JAX starts its threads
    parser = common.base_parser(NAME, __doc__)
    parser.add_argument("--family", default="sit_stand", choices=synthetic.HELDOUT_FAMILIES,
                        help="the family held out of training (default %(default)s)")
    parser.add_argument("--old-data", default=None, metavar="DIR",
                        help="a prepared older synthetic set to compare with (optional)")
    parser.add_argument("--bodiff-steps", type=int, default=400, metavar="N")
    parser.add_argument("--avatarposer-steps", type=int, default=1200, metavar="N")
    parser.add_argument("--augment", action="store_true",
                        help="also train both models on the new set with the recipe's window "
                             "augmentation (recipes.RECIPE_AUGMENT) and add their rows")
    # --budget-s (common): here off by default, the step counts above are used instead
    parser.set_defaults(max_frames=240, no_fid=True, budget_s=None)
    args = parser.parse_args(argv)
    if args.budget_s is not None and not args.budget_s > 0:
        parser.error(f"--budget-s must be > 0, got {args.budget_s}")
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
    new_evals = [("test", new, "test"), ("heldout", new, "heldout")]
    sets = [("new", new, new_evals)]
    if args.augment:
        sets.append(("new_aug", new, new_evals))
    if args.old_data:
        old = Path(args.old_data).expanduser()
        sets.insert(0, ("old", old, [("old test", old, "test"), *new_evals]))
    rows, results = {}, {}
    for tag, data, evals in sets:
        for label, (params, cfg, info) in _train(args, out, data, tag).items():
            res = {"train": info}
            key = {lab: k for k, lab in MODELS}[label]
            # as the demo evaluates: BoDiffusion with its filter and the tracker fit
            model_options = runs.demo_model_options(options, key,
                                                    smooth_sigma=DEFAULT_SMOOTH_SIGMA)
            for name, where, split in evals:
                r = runs.evaluate_model(params, cfg, where, model_options, method=label,
                                        split=split, progress=not args.quiet)
                res[name] = {k: r.overall[k] for k in (*METRICS, "num_sequences")}
                runs.say(f"[{SETS[tag][0]}] {label} on {name}: MPJPE "
                         f"{r.overall['mpjpe_cm']:.2f} cm, MPJRE {r.overall['mpjre_deg']:.2f} "
                         "deg", args)
            res["gap_heldout_minus_test"] = {k: res["heldout"][k] - res["test"][k]
                                             for k in METRICS}
            results[f"{tag}/{label}"] = res
            rows[(label, tag)] = _row(label, tag, info, res)
    # the table of docs/synthetic_data.md: by model, then old / new / new + augmentation
    order = [(label, tag) for _, label in MODELS for tag in SETS if (label, tag) in rows]
    crop = f"first {options.max_frames} frames of each clip" if options.max_frames else "whole clips"
    how = (f"each model trained {args.budget_s:g} s" if args.budget_s is not None
           else f"fixed steps (BoDiffusion {args.bodiff_steps}, AvatarPoser "
                f"{args.avatarposer_steps})")
    sections = [
        f"Held-out family `{args.family}` (never in training); test = the new set's test split, "
        f"heldout = its `heldout` split ({crop}; BoDiffusion: {options.sampler} sampler, "
        f"{options.steps} steps, then a {DEFAULT_SMOOTH_SIGMA:g}-frame filter and the tracker fit, "
        f"as in the demo); {how}"
        + (f"; augmentation: {_describe(recipes.RECIPE_AUGMENT)}" if args.augment else "")
        + f". Machine: {runs.machine_info()}."
        + (" (TINY TEST: numbers mean nothing)" if args.tiny_test else ""),
        runs.simple_table(HEADERS, [rows[k] for k in order]),
    ]
    common.write_table(out, title=f"Held-out family: {args.family}", sections=sections,
                       results={"run": common.describe_run(args, new), "family": args.family,
                                "models": results})
    return 0


def _describe(aug) -> str:
    """One line of an AugmentConfig's active options."""
    parts = ["yaw"] if aug.yaw else []
    if aug.mirror_prob:
        parts.append(f"mirror {aug.mirror_prob:g}")
    if aug.stretch:
        parts.append(f"stretch {aug.stretch[0]:g}-{aug.stretch[1]:g}")
    if aug.pos_noise_m or aug.rot_noise_deg:
        parts.append(f"tracker noise {aug.pos_noise_m * 1e3:g} mm / {aug.rot_noise_deg:g} deg")
    if aug.dropout_prob:
        lo, hi = aug.dropout_frames
        parts.append(f"dropouts {aug.dropout_prob:g} of the windows, {lo}-{hi} frames")
    return ", ".join(parts) or "none"


if __name__ == "__main__":
    sys.exit(main())
