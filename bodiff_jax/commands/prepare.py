"""`bodiff prepare`: AMASS (or the bundled synthetic set) -> training/test arrays.

    bodiff prepare --amass-root ~/data/amass --body-model ~/smplh/male/model.npz --out prepared/
    bodiff prepare --synthetic                       # the bundled set, into the cache
    bodiff prepare --synthetic --out prepared-synth/

Resumable (run it again after an interruption: prepared sequences are not redone) and atomic.
"""

from __future__ import annotations

import argparse
import sys

from bodiff_jax.commands import _common as C
from bodiff_jax.errors import UserError


def _parser() -> argparse.ArgumentParser:
    _, examples, notes = C.split_doc(__doc__)
    p = C.make_parser(
        "bodiff prepare",
        "Turn AMASS sequence .npz files (protocol 1) or the bundled synthetic set into\n"
        "memory-mapped training/test arrays (x0 local 6D, 54-D sparse signal, joint positions,\n"
        "head transforms). Resumable and atomic; prints a summary.", examples, notes=notes,
        parents=(C.progress_options(),))
    p.add_argument(
        "--amass-root",
        metavar="DIR",
        help="folder holding the AMASS subsets (CMU/, BioMotionLab_NTroje/, "
        "MPI_HDM05/ ...) or a synthetic set root",
    )
    p.add_argument(
        "--body-model",
        metavar="PATH|default",
        help="SMPL-H model.npz (protocol 1: the male model, betas 0), or 'default' "
        "for the built-in SMPL skeleton (default with --synthetic)",
    )
    p.add_argument(
        "--out", metavar="DIR", help="output folder (with --synthetic: default the cache)"
    )
    p.add_argument(
        "--synthetic",
        action="store_true",
        help="prepare the bundled synthetic motion set (generated on first use)",
    )
    p.add_argument(
        "--splits",
        metavar="protocol1|DIR",
        help="split lists: 'protocol1' (default for AMASS) or a folder with "
        "train_split.txt and test_split.txt (default: <root>/splits when present)",
    )
    p.add_argument(
        "--min-frames",
        type=int,
        default=None,
        help="skip sequences with fewer frames at 60 fps (default 42, official)",
    )
    return p


def _run(args) -> int:
    from bodiff_jax.data import prepare

    kwargs = {"progress": not args.quiet}
    if args.min_frames is not None:
        if args.min_frames < 2:
            raise UserError(f"--min-frames must be >= 2, got {args.min_frames}")
        kwargs["min_frames"] = args.min_frames
    if args.synthetic:
        if args.amass_root:
            raise UserError("--synthetic and --amass-root exclude each other")
        from bodiff_jax.data import synthetic

        root = synthetic.ensure_default_set(progress=kwargs["progress"])
        out = args.out or str(prepare.default_prepared_dir(root))
        summary = prepare.prepare_dataset(
            root, args.body_model or "default", out, splits=args.splits, **kwargs
        )
    else:
        if not args.amass_root:
            raise UserError("give --amass-root DIR (or --synthetic for the bundled set)")
        if not args.body_model:
            raise UserError(
                "give --body-model PATH (protocol 1: smplh/male/model.npz) or "
                "--body-model default for the built-in skeleton"
            )
        if not args.out:
            raise UserError("give --out DIR for the prepared arrays")
        C.check_writable_dir(args.out, "--out")
        summary = prepare.prepare_dataset(
            args.amass_root, args.body_model, args.out, splits=args.splits, **kwargs
        )
    print(summary.format())
    if summary.num_sequences == 0:
        print(
            "bodiff prepare: no sequence could be prepared (see the skipped files above)",
            file=sys.stderr,
        )
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    """`bodiff prepare`: exit status 0, or 2 with one line on stderr for a user error."""
    from bodiff_jax.commands import _common

    return _common.run_command("bodiff prepare", _main, argv)


def _main(argv: list[str] | None = None) -> int:
    try:
        args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    except SystemExit as exc:  # --help (0) or a usage error (2), already printed
        return int(exc.code or 0)
    try:
        return _run(args)
    except UserError:
        raise
    except (ValueError, OSError) as err:  # the data's own problems, named by prepare
        raise UserError(str(err)) from err


if __name__ == "__main__":
    sys.exit(main())
