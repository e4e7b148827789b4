"""`bodiff signal`: the (T, 54) sparse signal that `bodiff sample --input` takes, from an AMASS
.npz or a BVH file, in the training frame (the Z-up AMASS world, 60 fps).

    bodiff signal --input walk_poses.npz --out walk_sparse.npy
    bodiff signal --input take.bvh --out take_sparse.npy
    bodiff signal --input take.bvh --joint-map my_rig.json --up y --out s.npy
    bodiff sample --checkpoint model.pt --input take_sparse.npy --out take_pred.npz

AMASS: the `poses` / `trans` of the file at 60 fps (120 fps taken every second frame, other
rates resampled) through the body model (--body-model: the SMPL-H model the data comes with;
'default' = the built-in skeleton), as training data is prepared. BVH: read as it comes
(position channels on any joint, any rotation order, units and up axis from the skeleton,
feet put on the floor; bodiff_jax/data/bvh.py), its joints found by name in the common rigs
(--joint-map or --joints for the rest), retargeted onto the SMPL body by fitting bone
directions and the head and hand orientations (whatever the file's rest pose), resampled to
60 fps and prepared exactly as training data is (bodiff_jax/data/retarget.py). What was
decided is printed.
Frame 0 only feeds the first velocity: N frames in give N - 1 signal frames.

The 54 columns: global 6D of head, left wrist, right wrist (first two columns of each
rotation matrix), their 6D frame-to-frame rotations inv(R_t-1) R_t, their positions (m), and
their position deltas p_t - p_t-1.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from bodiff_jax.commands import _common as C
from bodiff_jax.errors import UserError

TRAINING_FPS = 60.0
# Y-up -> Z-up (x, y, z) -> (x, -z, y): a rotation (det +1) about +X by +90 degrees.
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

# ---------------------------------------------------------------------------------------------
# The up axis of a sparse signal


def signal_up_axis(sparse: np.ndarray) -> tuple[int, dict[str, float]]:
    """(axis 0/1/2, evidence) of the world's up axis in a (T, 54) signal.

    The head's local Y axis (columns 3:6, the head rotation's second column) points up in the
    world for an upright head, and the head sits above the wrists; both are averaged over the
    frames: the axis with the largest |mean head-up component| + |mean head-minus-wrists| is
    up. The evidence: head height (mean position) and head-up component along Y and Z.
    """
    s = np.asarray(sparse, np.float64)
    head_up = s[:, 3:6].mean(axis=0)
    head = s[:, 36:39]
    wrists = 0.5 * (s[:, 39:42] + s[:, 42:45])
    above = (head - wrists).mean(axis=0)
    score = np.abs(head_up) + np.abs(above) / max(1e-6, float(np.abs(above).max()))
    axis = int(np.argmax(score))
    evidence = {"head_height_y": float(head[:, 1].mean()), "head_height_z": float(head[:, 2].mean()),
                "head_up_y": float(head_up[1]), "head_up_z": float(head_up[2])}
    return axis, evidence


def rotate_signal(sparse: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """The signal of the same motion in a world turned by `rot` (3, 3): global rotations and
    positions (and deltas) are left-multiplied; the frame-to-frame rotations do not change."""
    s = np.asarray(sparse, np.float64).copy()
    t = s.shape[0]
    six = s[:, :18].reshape(t, 3, 2, 3)  # joint, column, xyz
    s[:, :18] = np.einsum("ij,tkcj->tkci", rot, six).reshape(t, 18)
    for lo in (36, 45):
        s[:, lo:lo + 9] = np.einsum("ij,tkj->tki", rot, s[:, lo:lo + 9].reshape(t, 3, 3)
                                    ).reshape(t, 9)
    return s.astype(np.float32)


def to_training_frame(sparse: np.ndarray, up: str = "auto", *, where: str = "input",
                      say=lambda msg: None) -> np.ndarray:
    """A (T, 54) signal in the Z-up training world. up: "auto" (detected, see
    `signal_up_axis`: a Y-up signal is turned to Z-up, an X-up one refused), "z" (taken as it
    is), or another of C.UP_AXES (turned so that axis is +Z). Says what it assumed."""
    if up == "z":
        say(f"{where}: taken as Z-up (--up z)")
        return sparse
    if up == "y":
        say(f"{where}: Y-up (--up y), turned to the Z-up training world")
        return rotate_signal(sparse, Y_UP_TO_Z_UP)
    if up != "auto":
        from bodiff_jax.data.bvh import up_rotation
        from bodiff_jax.vr.conventions import parse_axis

        say(f"{where}: {up}-up (--up {up}), turned to the Z-up training world")
        return rotate_signal(sparse, up_rotation(parse_axis(up))[0])
    axis, ev = signal_up_axis(sparse)
    facts = (f"head at {ev['head_height_z']:.2f} m along Z / {ev['head_height_y']:.2f} m along "
             f"Y, head-up vector Z {ev['head_up_z']:+.2f} / Y {ev['head_up_y']:+.2f}")
    if axis == 2:
        say(f"{where}: Z-up as the training data ({facts})")
        return sparse
    if axis == 1:
        say(f"{where}: looks Y-up ({facts}); turned to the Z-up training world "
            "(--up z keeps it as it is)")
        return rotate_signal(sparse, Y_UP_TO_Z_UP)
    raise UserError(f"{where}: the head is above the wrists along X ({facts}); the models are "
                    "trained in the Z-up AMASS world: give --up z or --up y, or convert it")


# ---------------------------------------------------------------------------------------------
# Sources


def signal_from_bvh(path, *, joints: str | None = None, joint_map: str | None = None,
                    scale: float | None = None, up: str = "auto",
                    say=lambda msg: None) -> np.ndarray:
    """The (T, 54) training-frame signal of a BVH file: placed (units, up axis, floor),
    retargeted onto the SMPL body and prepared as training data is (see the module docstring).
    joints: "HEAD,LEFT,RIGHT" joint names; joint_map: a JSON file role -> joint name."""
    from bodiff_jax.geometry.body_model import load_body_model
    from bodiff_jax.data import bvh, bvh_rigs, retarget
    from bodiff_jax.data.prepare import prepare_sequence

    roles = bvh_rigs.load_joint_map(joint_map) if joint_map else {}
    if joints:
        wanted = [j.strip() for j in joints.split(",")]
        if len(wanted) != 3:
            raise UserError(f"--joints {joints!r}: give three names HEAD,LEFT,RIGHT")
        roles.update(zip(("head", "left_wrist", "right_wrist"), wanted))
    try:
        scene = bvh.load_bvh(path, scale=scale, up=up, joint_map=roles,
                             target_fps=TRAINING_FPS)
        motion = retarget.retarget(scene)
    except (bvh.BvhError, bvh_rigs.JointMapError) as err:
        raise UserError(str(err)) from err
    for note in scene.notes:
        say(f"{path}: {note}")
    worst = int(np.nanargmax(motion.error_cm))
    say(f"{path}: retargeted onto SMPL, joint error {np.nanmean(motion.error_cm):.1f} cm on "
        f"average (worst {motion.error_cm[worst]:.1f} cm at joint {worst}; includes the two "
        "skeletons' different bone lengths)")
    n = motion.pose_aa.shape[0]
    poses, trans = motion.pose_aa.reshape(n, 66), motion.trans
    if abs(scene.source_fps - TRAINING_FPS) > 1e-3:
        say(f"{path}: {scene.source_fps:g} fps resampled to {TRAINING_FPS:g}")
    if poses.shape[0] < 2:
        raise UserError(f"{path}: {poses.shape[0]} frame(s) at 60 fps; need at least 2")
    out = prepare_sequence({"poses": poses, "trans": trans, "path": str(path)},
                           load_body_model("default"))
    return np.asarray(out["sparse"], np.float32)


def signal_from_amass(path, body_model="default") -> np.ndarray:
    """The (T, 54) signal of an AMASS .npz, as training data is prepared."""
    from bodiff_jax.geometry.body_model import load_body_model
    from bodiff_jax.data.amass import load_amass_sequence
    from bodiff_jax.data.prepare import prepare_sequence

    try:
        model = load_body_model(body_model)
        seq = load_amass_sequence(path)
        return np.asarray(prepare_sequence(seq, model)["sparse"], np.float32)
    except OSError as err:
        raise UserError(f"{path}: cannot read ({err})") from err
    except ValueError as err:  # AmassFormatError, SkipSequence, a bad body model
        raise UserError(str(err)) from err


# ---------------------------------------------------------------------------------------------
# The command


def build_parser():
    first, examples, notes = C.split_doc(__doc__)
    p = C.make_parser("bodiff signal", first, examples, notes=notes)
    p.add_argument("--input", required=True, metavar="FILE",
                   help="an AMASS .npz (poses, trans) or a .bvh")
    p.add_argument("--out", required=True, metavar="FILE.npy", help="the (T, 54) signal")
    p.add_argument("--body-model", default="default", metavar="PATH",
                   help="AMASS: 'default' or an SMPL-H .npz/.pkl")
    p.add_argument("--joints", default=None, metavar="HEAD,LEFT,RIGHT",
                   help="BVH: the head, left and right wrist joint names (default: by name)")
    p.add_argument("--joint-map", default=None, metavar="FILE",
                   help="BVH: a JSON object role -> joint name for joints the name rules miss "
                        "(roles: pelvis, chest, neck, head, left_/right_ collar, shoulder, "
                        "elbow, wrist, hip, knee, ankle, foot)")
    p.add_argument("--scale", type=float, default=None, metavar="M",
                   help="BVH: metres a file unit (default: from the skeleton's size)")
    C.add_up_option(p, "BVH: the file's up axis")
    p.add_argument("--max-frames", type=int, default=None, metavar="N",
                   help="keep the first N signal frames")
    p.add_argument("--quiet", action="store_true", help="no messages")
    return p


def main(argv: list[str] | None = None) -> int:
    """`bodiff signal`: exit status 0, or 2 with one line on stderr for a user error."""
    return C.run_command("bodiff signal", _main, argv)


def _main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    say = C.messenger("bodiff signal", args.quiet)
    src, out = Path(args.input), Path(args.out)
    if not src.is_file():
        raise UserError(f"--input {src}: no such file")
    if out.suffix.lower() != ".npy":
        raise UserError(f"--out {out}: must end with .npy")
    C.check_writable(out, "--out")
    C.positive("--max-frames", args.max_frames)
    if args.scale is not None and not args.scale > 0:
        raise UserError(f"--scale must be > 0, got {args.scale}")
    suffix = src.suffix.lower()
    if suffix == ".bvh":
        sparse = signal_from_bvh(src, joints=args.joints, joint_map=args.joint_map,
                                 scale=args.scale, up=args.up, say=say)
    elif suffix == ".npz":
        sparse = signal_from_amass(src, args.body_model)
    else:
        raise UserError(f"--input {src}: expected an AMASS .npz or a .bvh")
    if args.max_frames is not None:
        sparse = sparse[: args.max_frames]
    axis, ev = signal_up_axis(sparse)
    if axis != 2:
        say(f"warning: the result does not look Z-up (head-up vector Z {ev['head_up_z']:+.2f}, "
            f"Y {ev['head_up_y']:+.2f}); check --up")
    write_npy(out, sparse)
    print(f"wrote {out}: {sparse.shape[0]} frames x 54 at {TRAINING_FPS:g} fps (Z-up)")
    return 0


def write_npy(path: Path, arr: np.ndarray) -> Path:
    """An .npy written atomically (a temporary name, then moved into place)."""
    import io

    from bodiff_jax.io import fileio

    buf = io.BytesIO()
    np.save(buf, np.asarray(arr))
    return fileio.write_bytes(path, buf.getvalue())


if __name__ == "__main__":
    sys.exit(main())
