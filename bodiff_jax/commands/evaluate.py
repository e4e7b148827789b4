"""`bodiff evaluate`: metrics of a trained model on a prepared split.

    bodiff evaluate --checkpoint runs/tiny                          # synthetic test split
    bodiff evaluate --checkpoint runs/official --data DATA --body-model smplh/male/model.npz
    bodiff evaluate --checkpoint runs/tiny --steps 10 --sampler ddim --max-sequences 5

Samples (BoDiffusion) or predicts (AvatarPoser) every test sequence from its sparse signal,
runs FK with the body model, puts the head on the tracked head, and writes metrics.json (per
sequence and overall) and metrics.md (Table-1 columns, every metric, per sequence) to --out
(default <workdir>/eval_<split>). FID uses the project's extractor, trained once on the
training split and cached ($BODIFF_CACHE or ~/.cache/bodiff_jax, fid/); --no-fid skips it.
"""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bodiff evaluate", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    p.add_argument("--checkpoint", required=True, metavar="DIR",
                   help="training workdir, its checkpoints/ dir, or one step dir")
    p.add_argument("--data", default=None, metavar="DIR",
                   help="prepared data directory (`bodiff prepare --out`); default: the "
                        "bundled synthetic set")
    p.add_argument("--split", default="test", help="split to evaluate (default %(default)s)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output directory (default <workdir>/eval_<split>)")
    p.add_argument("--body-model", default="default", metavar="PATH",
                   help="body model for FK: 'default' or an SMPL-H .npz/.pkl (the one the "
                        "data was prepared with)")
    p.add_argument("--steps", type=int, default=50, help="sampling steps (default 50)")
    p.add_argument("--sampler", choices=("official", "ddim", "ddpm"), default="official")
    p.add_argument("--stride", type=int, default=None,
                   help="frames between window starts (default 20 at W = 41, else W // 2)")
    p.add_argument("--ik-steps", type=int, default=0,
                   help="AvatarPoser hand IK refinement steps (default 0: off)")
    p.add_argument("--max-sequences", type=int, default=None, metavar="N",
                   help="evaluate the first N sequences (default: all)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N",
                   help="crop each sequence to its first N frames (default: whole)")
    p.add_argument("--no-fid", action="store_true", help="skip the FID")
    p.add_argument("--fid-steps", type=int, default=300,
                   help="extractor training steps when none is cached (default 300)")
    p.add_argument("--fid-extractor", default=None, metavar="NPZ",
                   help="use this saved extractor (fid.save_extractor) instead")
    p.add_argument("--raw-params", action="store_true",
                   help="use the raw parameters instead of the EMA ones")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from bodiff_jax import evaluate as E
    from bodiff_jax.metrics import TABLE1_COLUMNS, metrics_markdown

    try:
        options = E.EvalOptions(steps=args.steps, stride=args.stride, sampler=args.sampler,
                                ik_steps=args.ik_steps, max_sequences=args.max_sequences,
                                max_frames=args.max_frames, fid=not args.no_fid,
                                fid_steps=args.fid_steps, seed=args.seed)
        result = E.evaluate_checkpoint(
            args.checkpoint, args.data, args.split, out_dir=args.out, options=options,
            body_model=args.body_model, use_ema=not args.raw_params,
            fid_extractor_path=args.fid_extractor, progress=not args.quiet)
    except (ValueError, FileNotFoundError) as err:
        print(f"bodiff evaluate: error: {err}", file=sys.stderr)
        return 2
    print(metrics_markdown({result.method: result.overall}, TABLE1_COLUMNS), end="")
    print(f"{result.overall['num_sequences']} sequences, {result.info['frames']} frames, "
          f"{result.info['total_seconds']:.1f} s")
    print(f"wrote {result.info['metrics_json']} and {result.info['metrics_md']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
