"""Synthetic tracker input: a synthetic full-body motion rendered into device poses and
session records (demos and tests without a headset).
"""

from __future__ import annotations

import math

import numpy as np

from bodiff_jax.geometry import skeleton as sk
from bodiff_jax.data.synthetic.motion_set import SyntheticConfig, generate_sequence
from bodiff_jax.geometry.geometry_np import axis_angle_to_matrix, forward_kinematics
from bodiff_jax.vr.adapter import DeviceAdapter
from bodiff_jax.vr.calibration import reference_pose
from bodiff_jax.vr.session import session_jsonl_lines


def synthetic_motion(seed: int = 0, seconds: float = 2.0) -> dict[str, np.ndarray]:
    """A synthetic motion (data.synthetic.generate_sequence, 60 fps) on the default skeleton:
    dict(times (T,), global_rotmats (T, 22, 3, 3), positions (T, 22, 3), pose_aa (T, 22, 3),
    trans (T, 3)) in the training frame (float64)."""
    seconds = max(float(seconds), 0.5)
    seq = generate_sequence(int(seed), SyntheticConfig(min_seconds=seconds, max_seconds=seconds))
    n = seq["poses"].shape[0]
    aa = np.asarray(seq["poses"][:, :66], np.float64).reshape(n, 22, 3)
    rot, pos = forward_kinematics(axis_angle_to_matrix(aa), None, seq["trans"])
    return {"times": np.arange(n) / float(seq["mocap_framerate"]), "global_rotmats": rot,
            "positions": pos, "pose_aa": aa, "trans": np.asarray(seq["trans"], np.float64)}


def device_poses_from_motion(
    adapter: DeviceAdapter, global_rotmats, positions
) -> tuple[np.ndarray, np.ndarray]:
    """Renders a full-body motion (T, 22, 3, 3) / (T, 22, 3) in the training frame to the
    device poses that would produce it: positions (T, 3, 3), quats (T, 3, 4) wxyz."""
    idx = list(sk.TRACKED_JOINTS)
    return adapter.devices_from_joints(np.asarray(global_rotmats)[:, idx],
                                       np.asarray(positions)[:, idx])


def synthetic_session_lines(
    adapter: DeviceAdapter,
    *,
    seed: int,
    seconds: float,
    calibration_seconds: float = 0.0,
    calibration_pose: str = "T",
) -> list[str]:
    """`synthetic_motion(seed, seconds)` as per-frame JSON records at 60 fps in the adapter's
    convention and quaternion order (uncalibrated: the adapter's calibration is not applied).
    With calibration_seconds > 0 the motion is preceded by that long (plus 0.2 s) of the
    calibration pose, so that a calibration has something to find."""
    motion = synthetic_motion(seed, seconds)
    rot, pos = motion["global_rotmats"], motion["positions"]
    if calibration_seconds > 0:
        n0 = math.ceil((calibration_seconds + 0.2) * 60)
        ref_rot, ref_pos = reference_pose(calibration_pose)
        rot = np.concatenate([np.broadcast_to(ref_rot, (n0, 22, 3, 3)), rot])
        pos = np.concatenate([np.broadcast_to(ref_pos, (n0, 22, 3)), pos])
    plain = DeviceAdapter(adapter.convention, device_to_joint=adapter.device_to_joint)
    p, q = device_poses_from_motion(plain, rot, pos)
    return session_jsonl_lines(np.arange(len(p)) / 60.0, p, q,
                               quat_order=adapter.convention.quat_order, digits=7)
