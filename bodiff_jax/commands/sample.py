"""`bodiff sample`: full-body motion from a trained model for one input.

    bodiff sample --checkpoint runs/demo/bodiffusion --input walk_poses.npz      # AMASS file
    bodiff sample --checkpoint runs/tiny --input sparse.npy --out pred.npz --gif pred.gif
    bodiff sample --checkpoint runs/tiny --input walk_poses.npz --bvh walk.bvh \\
        --amass-npz walk_pred.npz

--input is either an AMASS .npz (a `poses` key: it is loaded at 60 fps, run through the body
model and turned into the 54-D sparse signal of head and hands, docs/REFERENCE.md §4; frame 0 only
feeds the first velocity, so the output has N - 1 frames) or a (T, 54) sparse signal as .npy,
or .npz with a `sparse` key (or a single array). The model's local rotations go through FK and
the body is placed with its head on the tracked head.

--out (default <input stem>_pred.npz in the current directory) holds rot6d (T, 22, 6),
local_rotmats (T, 22, 3, 3), pose_aa (T, 22, 3), positions (T, 22, 3) world joints, trans (T, 3)
root translation, sparse (T, 54), fps. --bvh writes a BVH (Blender: File > Import > BVH),
--amass-npz an AMASS-layout .npz, --gif an animation (with the ground truth beside it for an
AMASS input). For an AMASS input the metrics against the file's own motion are printed.
"""

from __future__ import annotations

import argparse
import sys
import zipfile
from pathlib import Path

import numpy as np


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bodiff sample", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    p.add_argument("--checkpoint", required=True, metavar="DIR",
                   help="training workdir, its checkpoints/ dir, or one step dir")
    p.add_argument("--input", required=True, metavar="FILE",
                   help="AMASS .npz, or a (T, 54) sparse signal .npy / .npz")
    p.add_argument("--out", default=None, metavar="NPZ", help="predictions (.npz)")
    p.add_argument("--bvh", default=None, metavar="FILE", help="also write a BVH")
    p.add_argument("--bvh-axes", choices=("auto", "z-up", "y-up"), default="auto",
                   help="world up axis of the motion; z-up (AMASS) is rotated to BVH's Y-up "
                        "(default auto: from the data)")
    p.add_argument("--amass-npz", default=None, metavar="FILE",
                   help="also write an AMASS-layout .npz")
    p.add_argument("--gif", default=None, metavar="FILE", help="also write an animation "
                   "(.gif, or .mp4 with ffmpeg)")
    p.add_argument("--gif-frames", type=int, default=300,
                   help="animation frames at most (30 fps; default %(default)s)")
    p.add_argument("--body-model", default="default", metavar="PATH",
                   help="body model: 'default' or an SMPL-H .npz/.pkl (for an AMASS input "
                        "and for FK)")
    p.add_argument("--steps", type=int, default=50, help="sampling steps (default 50)")
    p.add_argument("--sampler", choices=("official", "ddim", "ddpm"), default="official")
    p.add_argument("--stride", type=int, default=None,
                   help="frames between window starts (default 20 at W = 41)")
    p.add_argument("--ik-steps", type=int, default=0, help="AvatarPoser hand IK steps")
    p.add_argument("--max-frames", type=int, default=None, metavar="N",
                   help="use only the first N frames")
    p.add_argument("--raw-params", action="store_true", help="raw instead of EMA parameters")
    p.add_argument("--seed", type=int, default=0)
    return p


def read_input(path: str | Path, body_model) -> dict:
    """{"sparse": (T, 54) float32, optionally "gt" (prepared sequence dict)} from a file."""
    from bodiff_jax import fileio
    from bodiff_jax.data.amass import load_amass_sequence
    from bodiff_jax.data.prepare import prepare_sequence

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: " + ("is a folder, not a file" if path.is_dir()
                                        else "no such file"))
    fileio.check_array_file(path)  # headers against the file's size, before any allocation
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise ValueError(f"{path}: not a readable .npy ({err})") from err
        return {"sparse": _check_sparse(arr, path)}
    if suffix != ".npz":
        raise ValueError(f"{path}: expected an AMASS .npz or a (T, 54) .npy/.npz")
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = list(z.files)
            if "poses" not in keys:
                if "sparse" in keys:
                    return {"sparse": _check_sparse(z["sparse"], path, "sparse")}
                if len(keys) == 1:
                    return {"sparse": _check_sparse(z[keys[0]], path, keys[0])}
                raise ValueError(f"{path}: neither an AMASS file ('poses') nor a sparse signal "
                                 f"('sparse' or a single array); keys: {keys}")
    except (OSError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path}: not a readable .npz ({err})") from err
    seq = load_amass_sequence(path)  # raises AmassFormatError / SkipSequence (ValueErrors)
    prepared = prepare_sequence(seq, body_model)
    return {"sparse": prepared["sparse"], "gt": prepared}


def _check_sparse(arr, path, key: str | None = None) -> np.ndarray:
    arr = np.asarray(arr)
    where = f"{path}" + (f"[{key!r}]" if key else "")
    if arr.ndim != 2 or arr.shape[1] != 54 or arr.shape[0] < 1:
        raise ValueError(f"{where}: expected a sparse signal of shape (T, 54), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"{where}: expected floats, got {arr.dtype}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{where}: non-finite value at frame {bad[0]}, feature {bad[1]}")
    return arr.astype(np.float32)


def _up_axis(positions: np.ndarray) -> int:
    """0, 1 or 2: the axis along which the head sits above the pelvis on average."""
    d = np.mean(positions[:, 15] - positions[:, 0], axis=0)
    return int(np.argmax(np.abs(d)))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import jax

    from bodiff_jax import evaluate as E
    from bodiff_jax import fileio, models
    from bodiff_jax.body_model import load_body_model
    from bodiff_jax.inference import predict_sequence
    from bodiff_jax.placement import place_prediction

    try:
        body_model = load_body_model(args.body_model)
        params, cfg, step_dir = E.load_model(args.checkpoint, use_ema=not args.raw_params)
        inp = read_input(args.input, body_model)
    except (ValueError, FileNotFoundError) as err:
        print(f"bodiff sample: error: {err}", file=sys.stderr)
        return 2
    sparse = inp["sparse"]
    gt = inp.get("gt")
    if args.max_frames is not None:
        if args.max_frames < 1:
            print("bodiff sample: error: --max-frames must be >= 1", file=sys.stderr)
            return 2
        sparse = sparse[: args.max_frames]
        if gt is not None:
            gt = {k: v[: args.max_frames] for k, v in gt.items()}
    offsets = np.asarray(body_model.rest_offsets(None), np.float32)
    method = models.display_name(cfg.model)
    print(f"bodiff sample: {method} ({step_dir}) on {args.input}: {len(sparse)} frames",
          file=sys.stderr, flush=True)
    pred6d = predict_sequence(params, cfg, sparse, jax.random.key(args.seed),
                              steps=args.steps, stride=args.stride, sampler=args.sampler,
                              ik_steps=args.ik_steps, rest_offsets=offsets)
    placed = place_prediction(np.asarray(pred6d), sparse, offsets)

    out = Path(args.out) if args.out else Path.cwd() / f"{Path(args.input).stem}_pred.npz"
    if out.suffix != ".npz":
        out = out.with_suffix(".npz")
    fileio.write_npz(out, {**placed, "sparse": sparse, "fps": np.asarray(60.0),
                    "method": np.asarray(method), "checkpoint": np.asarray(str(step_dir))})
    print(f"wrote {out}")
    if gt is not None and len(sparse) >= 4:
        from bodiff_jax.metrics import metrics_markdown, motion_metrics

        m = motion_metrics(placed["positions"], placed["pose_aa"], gt["positions"],
                           gt["pose_aa"])
        print(metrics_markdown({method: m}, ("mpjpe_cm", "mpjre_deg", "mpjve_cm_s",
                                             "jitter_km_s3", "hand_pe_cm")), end="")
    if args.bvh:
        from bodiff_jax import export

        up = {"z-up": 2, "y-up": 1}.get(args.bvh_axes, _up_axis(placed["positions"]))
        export.write_bvh(args.bvh, placed["local_rotmats"], offsets, placed["trans"],
                         fps=60.0, z_up_to_y_up=(up == 2))
        print(f"wrote {args.bvh}")
    if args.amass_npz:
        from bodiff_jax import export

        export.write_amass_npz(args.amass_npz, placed["pose_aa"], placed["trans"], fps=60.0)
        print(f"wrote {args.amass_npz}")
    if args.gif:
        from bodiff_jax import viz

        seqs = [placed["positions"]] + ([np.asarray(gt["positions"])] if gt is not None else [])
        labels = [method] + (["ground truth"] if gt is not None else [])
        viz.animate_skeletons(seqs, labels, args.gif, fps=30.0, max_frames=args.gif_frames,
                              title=Path(args.input).name)
        print(f"wrote {args.gif}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
