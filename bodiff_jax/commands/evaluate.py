"""`bodiff evaluate`: metrics of a trained model, or the official weights, on a prepared split.

    bodiff evaluate --checkpoint runs/tiny                          # synthetic test split
    bodiff evaluate --checkpoint runs/official --data DATA --body-model smplh/male/model.npz
    bodiff evaluate --checkpoint ema_0.9999_600000.pt --data DATA --body-model model.npz
    bodiff evaluate --checkpoint runs/tiny --steps 10 --sampler ddim --max-sequences 5

Samples (BoDiffusion) or predicts (AvatarPoser) every test sequence from its sparse signal,
runs FK with the body model, puts the head on the tracked head, and writes metrics.json (per
sequence and overall) and metrics.md (Table-1 columns, every metric, per sequence) to --out
(default <workdir>/eval_<split>, or eval_<weights stem>_<split> in the current directory for a
weights file). Official weights (.pt with the torch extra, or .npz of the state dict) are
sampled as the official test script does (sampler official, 50 steps, stride 20). FID uses
the project's extractor, trained once on the training split and cached ($BODIFF_CACHE or
~/.cache/bodiff_jax, fid/); --no-fid skips it.
"""

from __future__ import annotations

import sys
from pathlib import Path

from bodiff_jax.commands import _common as C
from bodiff_jax.errors import UserError


def build_parser():
    first, examples, notes = C.split_doc(__doc__)
    p = C.make_parser("bodiff evaluate", first, examples, notes=notes, parents=(
        C.checkpoint_options(), C.data_options(help_default="default: the bundled synthetic "
                                               "set"),
        C.sampling_options(steps=None), C.progress_options()))
    p.add_argument("--split", default="test", help="split to evaluate")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output directory (default <workdir>/eval_<split>)")
    p.add_argument("--body-model", default="default", metavar="PATH",
                   help="body model for FK: 'default' or an SMPL-H .npz/.pkl (the one the "
                        "data was prepared with)")
    p.add_argument("--ik-steps", type=int, default=0,
                   help="AvatarPoser hand IK refinement steps (0: off)")
    p.add_argument("--max-sequences", type=int, default=None, metavar="N",
                   help="evaluate the first N sequences (default: all)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N",
                   help="crop each sequence to its first N frames (default: whole)")
    p.add_argument("--no-fid", action="store_true", help="skip the FID")
    p.add_argument("--fid-steps", type=int, default=300,
                   help="extractor training steps when none is cached")
    p.add_argument("--fid-extractor", default=None, metavar="NPZ",
                   help="use this saved extractor (fid.save_extractor) instead")
    p.add_argument("--measure-steps", action="store_true",
                   help="instead: evaluate 5/10/20/50 steps (no FID) and record the fewest "
                        "within 0.05 cm MPJPE of 50 as the checkpoint's default steps "
                        "(sampling_steps.json in its step folder; training checkpoints only)")
    return p


def main(argv: list[str] | None = None) -> int:
    """`bodiff evaluate`: exit status 0, or 2 with one line on stderr for a user error."""
    return C.run_command("bodiff evaluate", _main, argv)


def _main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    for name in ("steps", "stride", "max_sequences", "max_frames", "fid_steps"):
        C.positive("--" + name.replace("_", "-"), getattr(args, name))
    if args.ik_steps < 0:
        raise UserError(f"--ik-steps must be >= 0, got {args.ik_steps}")
    if args.data is not None and not Path(args.data).expanduser().is_dir():
        raise UserError(f"--data {args.data}: no such directory (expected the --out of "
                        "`bodiff prepare`)")
    if args.fid_extractor is not None and not Path(args.fid_extractor).is_file():
        raise UserError(f"--fid-extractor {args.fid_extractor}: no such file")
    say = C.messenger("bodiff evaluate", args.quiet)
    model = C.resolve_model(args.checkpoint, use_ema=not args.no_ema, say=say)
    out = args.out
    if out is None and model.kind == "official":
        out = str(Path.cwd() / f"eval_{model.source.stem}_{args.split}")
    C.check_writable_dir(out, "--out")

    from bodiff_jax.evaluation import evaluate as E
    from bodiff_jax.evaluation.metrics import TABLE1_COLUMNS, metrics_markdown

    if args.measure_steps:
        return _measure_steps(args, model, E)
    options = E.EvalOptions(steps=C.default_steps(args.steps, model), stride=args.stride, sampler=args.sampler,
                            ik_steps=args.ik_steps, max_sequences=args.max_sequences,
                            fit_trackers=C.fit_trackers_for(args.fit_trackers, model),
                            smooth_sigma=C.smooth_sigma_for(args.smooth, model),
                            max_frames=args.max_frames, fid=not args.no_fid,
                            fid_steps=args.fid_steps, seed=args.seed)
    try:
        result = E.evaluate_checkpoint(
            model.source, args.data, args.split, out_dir=out, options=options,
            body_model=args.body_model, use_ema=not args.no_ema,
            fid_extractor_path=args.fid_extractor, progress=not args.quiet)
    except FileNotFoundError as err:  # a missing split / body model file
        raise UserError(str(err)) from err
    except ValueError as err:
        if isinstance(err, UserError):
            raise
        raise UserError(str(err)) from err
    print(metrics_markdown({result.method: result.overall}, TABLE1_COLUMNS), end="")
    print(f"{result.overall['num_sequences']} sequences, {result.info['frames']} frames, "
          f"{result.info['total_seconds']:.1f} s")
    print(f"wrote {result.info['metrics_json']} and {result.info['metrics_md']}")
    return 0


def _measure_steps(args, model, E) -> int:
    from bodiff_jax.evaluation import sampling_steps as S
    from bodiff_jax.evaluation.metrics import metrics_markdown

    if model.kind == "official":
        raise UserError("--measure-steps: official weights keep the official 50 steps; the "
                        "curve is for checkpoints trained here")
    options = E.EvalOptions(sampler=args.sampler, stride=args.stride, ik_steps=args.ik_steps,
                            max_sequences=args.max_sequences, max_frames=args.max_frames,
                            fit_trackers=C.fit_trackers_for(args.fit_trackers, model),
                            smooth_sigma=C.smooth_sigma_for(args.smooth, model), fid=False,
                            seed=args.seed)
    try:
        record = S.measure_default_steps(model.source, args.data, args.split, options=options,
                                         body_model=args.body_model, use_ema=not args.no_ema,
                                         progress=not args.quiet)
    except ValueError as err:
        raise UserError(str(err)) from err
    rows = {f"{k} steps": v for k, v in record["curve"].items()}
    print(metrics_markdown(rows, ("mpjpe_cm", "mpjre_deg", "jitter_km_s3", "seconds")), end="")
    print(f"default steps {record['default_steps']} (the fewest within "
          f"{record['tolerance_cm']} cm MPJPE of {record['reference_steps']}); wrote "
          f"{record['path']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
