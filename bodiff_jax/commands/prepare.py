"""`bodiff prepare`: AMASS, a folder of BVH takes, or a bundled set -> training/test arrays.

    bodiff prepare --amass-root ~/data/amass --body-model ~/smplh/male/model.npz --out prepared/
    bodiff prepare --bvh-root ~/mocap/takes --out prepared-mocap/
    bodiff prepare --real                            # the bundled real-motion set, into the cache
    bodiff prepare --synthetic --out prepared-synth/

BVH takes are read as they come (units, up axis, position channels and rig found from the file;
--joint-map, --scale and --up where they cannot be), retargeted onto the SMPL body and prepared
exactly as AMASS sequences are; a file that cannot be placed is reported and skipped.
Split lists: <root>/splits/{train,test}_split.txt when present, else one take in ten is a test
take.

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
        "Turn AMASS sequence .npz files, a folder of BVH takes or a bundled set into\n"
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
    p.add_argument("--real", action="store_true",
                   help="prepare the bundled real-motion set (Bandai Namco, retargeted)")
    p.add_argument("--bvh-root", metavar="DIR",
                   help="a folder of BVH takes (searched recursively)")
    p.add_argument("--joint-map", metavar="FILE",
                   help="BVH: a JSON object role -> joint name for joints the name rules miss")
    p.add_argument("--scale", type=float, default=None, metavar="M",
                   help="BVH: metres a file unit (default: from the skeleton's size)")
    C.add_up_option(p, "BVH: the files' up axis")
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
    sources = [n for n, v in (("--synthetic", args.synthetic), ("--real", args.real),
                              ("--amass-root", args.amass_root), ("--bvh-root", args.bvh_root))
               if v]
    if len(sources) > 1:
        raise UserError(f"{' and '.join(sources)} exclude each other")
    if args.real:
        from bodiff_jax.data import bandai

        root = bandai.ensure_real_set(progress=kwargs["progress"])
        out = args.out or str(prepare.default_prepared_dir(root))
        summary = prepare.prepare_dataset(root, args.body_model or "default", out,
                                          splits=bandai.real_splits(root), **kwargs)
    elif args.bvh_root:
        from bodiff_jax.data import bvh_rigs
        from bodiff_jax.data.bvh_prepare import prepare_bvh_dataset

        if not args.out:
            raise UserError("give --out DIR for the prepared arrays")
        if args.scale is not None and not args.scale > 0:
            raise UserError(f"--scale must be > 0, got {args.scale}")
        C.check_writable_dir(args.out, "--out")
        joint_map = bvh_rigs.load_joint_map(args.joint_map) if args.joint_map else None
        summary = prepare_bvh_dataset(args.bvh_root, args.out,
                                      body_model=args.body_model or "default", scale=args.scale,
                                      up=args.up, joint_map=joint_map, progress=kwargs["progress"],
                                      min_frames=kwargs.get("min_frames"))
    elif args.synthetic:
        from bodiff_jax.data.synthetic import motion_set as synthetic

        root = synthetic.ensure_default_set(progress=kwargs["progress"])
        out = args.out or str(prepare.default_prepared_dir(root))
        summary = prepare.prepare_dataset(
            root, args.body_model or "default", out, splits=args.splits, **kwargs
        )
    else:
        if not args.amass_root:
            raise UserError("give --amass-root DIR, --bvh-root DIR, --real or --synthetic")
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
