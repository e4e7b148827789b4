"""`bodiff sample`: full-body motion from a trained model or the official weights for one input.

    bodiff sample --checkpoint runs/demo/bodiffusion --input walk_poses.npz      # AMASS file
    bodiff sample --checkpoint ema_0.9999_600000.pt --input sparse.npy           # official
    bodiff sample --checkpoint runs/tiny --input sparse.npy --out pred.npz --gif pred.gif
    bodiff sample --checkpoint runs/tiny --input walk_poses.npz --bvh walk.bvh --amass-npz w.npz
    bodiff sample --checkpoint runs/tiny --input takes/ --out takes_pred/    # a folder

--checkpoint: a training workdir, its checkpoints/ folder, one step folder, or the official
BoDiffusion weights (a .pt state dict, read with the torch extra, or an .npz of it): these are
sampled as the official test script does (official DiT, eps prediction, sampler "official",
50 steps, windows of 41 frames every 20).

--input is an AMASS .npz (a `poses` key: loaded at 60 fps, run through the body model and
turned into the 54-D signal of head and hands; frame 0 only feeds the first velocity, so the
output has N - 1 frames), or a (T, 54) signal as .npy, or .npz with a `sparse` key (or a single
array); `bodiff signal` makes one from an AMASS or BVH file. The models are trained in the
Z-up AMASS world at 60 fps: --up auto checks a signal's up axis (the head's up vector and its
height over the wrists), says what it found, and turns a Y-up signal to Z-up.

--out (default <input stem>_pred.npz in the current directory) holds rot6d (T, 22, 6),
local_rotmats (T, 22, 3, 3), pose_aa (T, 22, 3), positions (T, 22, 3) world joints, trans (T, 3)
root translation, sparse (T, 54), fps. --bvh writes a BVH (Blender: File > Import > BVH),
--amass-npz an AMASS-layout .npz, --gif an animation (with the ground truth beside it for an
AMASS input). For an AMASS input the metrics against the file's own motion are printed.
Every output path is checked before sampling starts.

--input DIR samples every .npz / .npy in the folder together (batch_inference: windows of
several sequences in one network call, the sequences spread over all local devices; sequence
i of the sorted file list uses fold_in(key(seed), i)) and writes <stem>_pred.npz for each to
--out DIR (default <folder name>_pred here); --gif / --bvh / --amass-npz need one file.
--steps defaults to the checkpoint's measured default (`bodiff evaluate --measure-steps`),
else 50.
"""

from __future__ import annotations

import sys
import zipfile
from pathlib import Path

import numpy as np

from bodiff_jax.commands import _common as C
from bodiff_jax.errors import UserError


def build_parser():
    first, examples, notes = C.split_doc(__doc__)
    p = C.make_parser("bodiff sample", first, examples, notes=notes, parents=(
        C.checkpoint_options(), C.sampling_options(steps=None), C.gif_options(frames=300),
        C.progress_options()))
    io = p.add_argument_group("input and output")
    io.add_argument("--input", required=True, metavar="FILE|DIR",
                    help="AMASS .npz, or a (T, 54) sparse signal .npy / .npz, or a folder of "
                         "them")
    C.add_up_option(io, "up axis of a (T, 54) signal, turned to the Z-up training world")
    io.add_argument("--out", default=None, metavar="NPZ",
                    help="predictions (.npz; default <input stem>_pred.npz here)")
    io.add_argument("--bvh", default=None, metavar="FILE", help="also write a BVH")
    io.add_argument("--bvh-up", choices=("auto", "z", "y"), default="auto", metavar="AXIS",
                    help="up axis of the motion written to --bvh: auto (from the data), z "
                         "(AMASS; rotated to BVH's Y-up) or y")
    io.add_argument("--amass-npz", default=None, metavar="FILE",
                    help="also write an AMASS-layout .npz")
    io.add_argument("--body-model", default="default", metavar="PATH",
                    help="body model: 'default' or an SMPL-H .npz/.pkl (for an AMASS input "
                         "and for FK)")
    io.add_argument("--max-frames", type=int, default=None, metavar="N",
                    help="use only the first N frames")
    p.add_argument("--ik-steps", type=int, default=0, help="AvatarPoser hand IK steps")
    return p


def read_input(path: str | Path, body_model) -> dict:
    """{"sparse": (T, 54) float32, optionally "gt" (prepared sequence dict)} from a file."""
    from bodiff_jax.io import fileio
    from bodiff_jax.data.amass import load_amass_sequence
    from bodiff_jax.data.prepare import prepare_sequence

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: " + ("is a folder, not a file" if path.is_dir()
                                       else "no such file"))
    fileio.check_array_file(path)  # headers against the file's size, before any allocation
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise UserError(f"{path}: not a readable .npy ({err})") from err
        return {"sparse": _check_sparse(arr, path)}
    if suffix != ".npz":
        raise UserError(f"{path}: expected an AMASS .npz or a (T, 54) .npy/.npz")
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = list(z.files)
            if "poses" not in keys:
                if "sparse" in keys:
                    return {"sparse": _check_sparse(z["sparse"], path, "sparse")}
                if len(keys) == 1:
                    return {"sparse": _check_sparse(z[keys[0]], path, keys[0])}
                raise UserError(f"{path}: neither an AMASS file ('poses') nor a sparse signal "
                                 f"('sparse' or a single array); keys: {keys}")
    except (OSError, EOFError, zipfile.BadZipFile) as err:
        raise UserError(f"{path}: not a readable .npz ({err})") from err
    try:
        seq = load_amass_sequence(path)
        prepared = prepare_sequence(seq, body_model)
    except ValueError as err:  # AmassFormatError / SkipSequence
        raise UserError(str(err)) from err
    return {"sparse": prepared["sparse"], "gt": prepared}


def _check_sparse(arr, path, key: str | None = None) -> np.ndarray:
    from bodiff_jax.geometry.tracking import check_sparse

    return check_sparse(arr, where=f"{path}" + (f"[{key!r}]" if key else ""))


def main(argv: list[str] | None = None) -> int:
    """`bodiff sample`: exit status 0, or 2 with one line on stderr for a user error."""
    return C.run_command("bodiff sample", _main, argv)


def _main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    say = C.messenger("bodiff sample", args.quiet)
    # Preflight: everything that would fail after sampling is checked first.
    C.positive("--steps", args.steps)
    C.positive("--stride", args.stride)
    C.positive("--max-frames", args.max_frames)
    C.positive("--gif-frames", args.gif_frames)
    if args.ik_steps < 0:
        raise UserError(f"--ik-steps must be >= 0, got {args.ik_steps}")
    if Path(args.input).is_dir():
        return _sample_folder(args, say)
    if not Path(args.input).is_file():
        raise UserError(f"--input {args.input}: no such file")
    out = Path(args.out) if args.out else Path.cwd() / f"{Path(args.input).stem}_pred.npz"
    if out.suffix != ".npz":
        out = out.with_suffix(".npz")
    C.check_writable(out, "--out")
    C.check_writable(args.bvh, "--bvh")
    C.check_writable(args.amass_npz, "--amass-npz")
    C.check_animation_path(args.gif)

    import jax

    from bodiff_jax.io import fileio
    from bodiff_jax import models
    from bodiff_jax.geometry.body_model import load_body_model
    from bodiff_jax.inference.sequence import predict_sequence
    from bodiff_jax.inference.placement import place_prediction

    try:
        body_model = load_body_model(args.body_model)
    except (OSError, ValueError) as err:
        raise UserError(f"--body-model {args.body_model}: {err}") from err
    model = C.resolve_model(args.checkpoint, use_ema=not args.no_ema, say=say)
    params, cfg = model.params, model.config
    args.steps = C.default_steps(args.steps, model)
    inp = read_input(args.input, body_model)
    sparse = inp["sparse"]
    gt = inp.get("gt")
    if gt is None:
        from bodiff_jax.commands.signal import to_training_frame

        sparse = to_training_frame(sparse, args.up, where=args.input, say=say)
    if args.max_frames is not None:
        sparse = sparse[: args.max_frames]
        if gt is not None:
            gt = {k: v[: args.max_frames] for k, v in gt.items()}
    offsets = np.asarray(body_model.rest_offsets(None), np.float32)
    method = models.display_name(cfg.model)
    say(f"{method} ({model.describe()}) on {args.input}: {len(sparse)} frames"
        + (f"; sampler {args.sampler}, {args.steps} steps" if models.is_denoiser(cfg.model)
           else ""))
    pred6d = predict_sequence(params, cfg, sparse, jax.random.key(args.seed),
                              steps=args.steps, stride=args.stride, sampler=args.sampler,
                              ik_steps=args.ik_steps, rest_offsets=offsets,
                              fit_trackers=C.fit_trackers_for(args.fit_trackers, model),
                              smooth_sigma=C.smooth_sigma_for(args.smooth, model))
    placed = place_prediction(np.asarray(pred6d), sparse, offsets)

    fileio.write_npz(out, {**placed, "sparse": sparse, "fps": np.asarray(60.0),
                    "method": np.asarray(method), "checkpoint": np.asarray(str(model.source))})
    print(f"wrote {out}")
    if gt is not None and len(sparse) >= 4:
        from bodiff_jax.evaluation.metrics import metrics_markdown, motion_metrics

        m = motion_metrics(placed["positions"], placed["pose_aa"], gt["positions"],
                           gt["pose_aa"])
        print(metrics_markdown({method: m}, ("mpjpe_cm", "mpjre_deg", "mpjve_cm_s",
                                             "jitter_km_s3", "hand_pe_cm")), end="")
    if args.bvh:
        from bodiff_jax.io import export
        from bodiff_jax.geometry.geometry_np import detect_up_axis

        up = {"z": 2, "y": 1}.get(args.bvh_up,
                                        detect_up_axis(placed["positions"])[0])
        export.write_bvh(args.bvh, placed["local_rotmats"], offsets, placed["trans"],
                         fps=60.0, z_up_to_y_up=(up == 2))
        print(f"wrote {args.bvh}")
    if args.amass_npz:
        from bodiff_jax.io import export

        export.write_amass_npz(args.amass_npz, placed["pose_aa"], placed["trans"], fps=60.0)
        print(f"wrote {args.amass_npz}")
    if args.gif:
        from bodiff_jax.io import viz

        seqs = [placed["positions"]] + ([np.asarray(gt["positions"])] if gt is not None else [])
        labels = [method] + (["ground truth"] if gt is not None else [])
        viz.animate_skeletons(seqs, labels, args.gif, fps=viz.DEFAULT_FPS,
                              max_frames=args.gif_frames, title=Path(args.input).name)
        print(f"wrote {args.gif}")
    return 0


def _sample_folder(args, say) -> int:
    """--input DIR: every .npz / .npy of the folder, predicted together."""
    folder = Path(args.input)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".npz", ".npy"))
    if not files:
        raise UserError(f"--input {folder}: no .npz / .npy files in the folder")
    for flag in ("gif", "bvh", "amass_npz"):
        if getattr(args, flag):
            raise UserError(f"--{flag.replace('_', '-')} needs one --input file, not a folder")
    out_dir = Path(args.out) if args.out else Path.cwd() / f"{folder.name}_pred"
    C.check_writable_dir(str(out_dir), "--out")
    out_dir.mkdir(parents=True, exist_ok=True)

    import jax

    from bodiff_jax import models
    from bodiff_jax.io import fileio
    from bodiff_jax.inference.batch import predict_sequences
    from bodiff_jax.geometry.body_model import load_body_model
    from bodiff_jax.inference.placement import place_prediction

    try:
        body_model = load_body_model(args.body_model)
    except (OSError, ValueError) as err:
        raise UserError(f"--body-model {args.body_model}: {err}") from err
    model = C.resolve_model(args.checkpoint, use_ema=not args.no_ema, say=say)
    params, cfg = model.params, model.config
    steps = C.default_steps(args.steps, model)
    sparses = []
    for path in files:
        sparse = read_input(path, body_model)["sparse"]
        if "poses" not in _npz_keys(path):
            from bodiff_jax.commands.signal import to_training_frame

            sparse = to_training_frame(sparse, args.up, where=str(path), say=say)
        sparses.append(sparse if args.max_frames is None else sparse[: args.max_frames])
    offsets = np.asarray(body_model.rest_offsets(None), np.float32)
    method = models.display_name(cfg.model)
    say(f"{method} ({model.describe()}) on {len(files)} files in {folder}: "
        f"{sum(len(s) for s in sparses)} frames, {len(jax.local_devices())} device(s)"
        + (f"; sampler {args.sampler}, {steps} steps" if models.is_denoiser(cfg.model) else ""))
    key = jax.random.key(args.seed)
    preds = predict_sequences(params, cfg, sparses,
                              [jax.random.fold_in(key, i) for i in range(len(files))],
                              steps=steps, stride=args.stride, sampler=args.sampler,
                              ik_steps=args.ik_steps, rest_offsets=offsets,
                              fit_trackers=C.fit_trackers_for(args.fit_trackers, model),
                              smooth_sigma=C.smooth_sigma_for(args.smooth, model))
    for path, sparse, pred in zip(files, sparses, preds):
        placed = place_prediction(pred, sparse, offsets)
        out = out_dir / f"{path.stem}_pred.npz"
        fileio.write_npz(out, {**placed, "sparse": sparse, "fps": np.asarray(60.0),
                               "method": np.asarray(method),
                               "checkpoint": np.asarray(str(model.source))})
    print(f"wrote {len(files)} predictions to {out_dir}")
    return 0


def _npz_keys(path: Path) -> list[str]:
    if path.suffix.lower() != ".npz":
        return []
    with np.load(path, allow_pickle=False) as z:
        return list(z.files)


if __name__ == "__main__":
    sys.exit(main())
