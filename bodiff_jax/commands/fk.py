"""`bodiff fk`: forward kinematics of a procedural motion on the default skeleton.

A small real pipeline with no data and no model file: sinusoidal joint rotations -> FK on the
default SMPL skeleton (docs/REFERENCE.md section 2) -> the 54-D sparse tracking signal (section 4).
Prints the shapes, the body's proportions and the first sparse frame; --out writes the
(T - 1, 54) signal as .npy for `bodiff sample --input`, in the training frame (the motion's Y-up
SMPL world turned to the Z-up AMASS world; --frame smpl keeps it Y-up).

    bodiff fk --frames 120 --seed 0
    bodiff fk --frames 600 --out walk_sparse.npy
    bodiff sample --checkpoint runs/demo/bodiffusion --input walk_sparse.npy
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from bodiff_jax.geometry import skeleton as sk
from bodiff_jax.commands import _common as C
from bodiff_jax.errors import UserError


def procedural_motion(num_frames: int, seed: int, fps: float = 60.0):
    """A deterministic, smooth, plausible-looking motion (SMPL frame, Y up).

    Each joint swings about its own random axis, `amp * sin(2 pi f t + phase)`, with small
    amplitudes for the root and spine; the root walks forward (+Z) at 1 m/s with a slight bob.

    Returns:
      pose_aa (T, 22, 3) local axis-angle, root_translation (T, 3), both float64.
    """
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(sk.NUM_JOINTS, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    amp = rng.uniform(0.1, 0.5, size=sk.NUM_JOINTS)
    amp[[0, 3, 6, 9]] *= 0.3  # root and spine move less
    freq = rng.uniform(0.5, 1.5, size=sk.NUM_JOINTS)  # Hz
    phase = rng.uniform(0.0, 2 * np.pi, size=sk.NUM_JOINTS)
    t = np.arange(num_frames)[:, None] / fps  # (T, 1) seconds
    angle = amp * np.sin(2 * np.pi * freq * t + phase)  # (T, 22)
    pose_aa = angle[..., None] * axes  # (T, 22, 3)
    trans = np.zeros((num_frames, 3))
    trans[:, 1] = 0.02 * np.sin(2 * np.pi * 2.0 * t[:, 0])  # bob
    trans[:, 2] = 1.0 * t[:, 0]  # walk forward
    return pose_aa, trans


def _parser() -> argparse.ArgumentParser:
    _, examples, notes = C.split_doc(__doc__)
    p = C.make_parser(
        "bodiff fk", "Forward kinematics of a procedural motion on the default SMPL skeleton, "
        "and its 54-D sparse\ntracking signal (head + wrists).", examples, notes=notes)
    p.add_argument("--frames", type=int, default=120, help="number of frames T (>= 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the procedural motion")
    p.add_argument("--fps", type=float, default=60.0,
                   help="frame rate of the motion (the models expect 60)")
    p.add_argument("--out", default=None, metavar="FILE.npy",
                   help="write the (T - 1, 54) sparse signal here")
    p.add_argument("--frame", choices=("training", "smpl"), default="training",
                   help="world of --out: training (Z-up, as the models are trained) or smpl "
                        "(Y-up, the motion's own)")
    p.add_argument("--quiet", action="store_true", help="no summary (only the file written)")
    return p


def main(argv: list[str] | None = None) -> int:
    """`bodiff fk`: exit status 0, or 2 with one line on stderr for a user error."""
    from bodiff_jax.commands import _common

    return _common.run_command("bodiff fk", _main, argv)


def _main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.frames < 2:
        _parser().error(
            f"--frames must be >= 2 (the sparse signal drops frame 0), got {args.frames}"
        )
    if not args.fps > 0:
        _parser().error(f"--fps must be positive, got {args.fps}")
    if args.out is not None:
        if Path(args.out).suffix.lower() != ".npy":
            raise UserError(f"--out {args.out}: must end with .npy")
        C.check_writable(args.out, "--out")

    import jax.numpy as jnp

    from bodiff_jax.geometry.kinematics import forward_kinematics
    from bodiff_jax.geometry.rotations import axis_angle_to_matrix
    from bodiff_jax.geometry.tracking import sparse_signal

    offsets = sk.default_rest_offsets()
    rest = sk.rest_joints_from_offsets(offsets)
    pose_aa, trans = procedural_motion(args.frames, args.seed, args.fps)
    local = axis_angle_to_matrix(jnp.asarray(pose_aa, jnp.float32))  # (T, 22, 3, 3)
    rot, pos = forward_kinematics(local, offsets, root_translation=trans)
    sparse = np.asarray(sparse_signal(rot, pos))  # (T-1, 54)
    pos = np.asarray(pos)

    y = pos[..., 1]
    span = np.linalg.norm(pos[:, sk.LEFT_WRIST] - pos[:, sk.RIGHT_WRIST], axis=-1)
    show = (lambda *a, **k: None) if args.quiet else print
    show(f"motion: {args.frames} frames at {args.fps:g} fps, seed {args.seed} (default skeleton)")
    show(f"  local rotations  {tuple(local.shape)}")
    show(f"  global rotations {tuple(rot.shape)}")
    show(f"  joint positions  {tuple(pos.shape)}")
    show(f"  sparse signal    {sparse.shape}  (frame 0 dropped)")
    show(
        f"rest pose: head {rest[sk.HEAD, 1] - rest[[10, 11], 1].min():.3f} m above the feet, "
        f"wrist span {np.linalg.norm(rest[sk.LEFT_WRIST] - rest[sk.RIGHT_WRIST]):.3f} m"
    )
    head_above_feet = y[:, sk.HEAD] - y[:, [10, 11]].min(axis=-1)
    show(
        f"motion: head {head_above_feet.min():.3f}..{head_above_feet.max():.3f} m above the "
        f"lower foot, wrist span {span.min():.3f}..{span.max():.3f} m, root travels "
        f"{np.linalg.norm(trans[-1] - trans[0]):.3f} m"
    )
    blocks = [
        ("global 6D  (head, lwrist, rwrist)", slice(0, 18)),
        ("velocity 6D inv(R_t-1) R_t      ", slice(18, 36)),
        ("positions  (m)                  ", slice(36, 45)),
        ("p_t - p_t-1 (m)                 ", slice(45, 54)),
    ]
    show("first sparse frame (frame 1):")
    for name, cols in blocks:
        show(
            f"  [{cols.start:2d}:{cols.stop:2d}] {name} "
            + " ".join(f"{v:+.4f}" for v in sparse[0, cols])
        )
    if args.out is not None:
        from bodiff_jax.commands.signal import Y_UP_TO_Z_UP, rotate_signal, write_npy

        out = rotate_signal(sparse, Y_UP_TO_Z_UP) if args.frame == "training" else sparse
        write_npy(Path(args.out), np.asarray(out, np.float32))
        print(f"wrote {args.out}: {out.shape[0]} x 54 sparse signal "
              f"({'Z-up training frame' if args.frame == 'training' else 'Y-up SMPL frame'}, "
              f"{args.fps:g} fps)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
