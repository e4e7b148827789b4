"""VR adapters, calibration, the frame-by-frame signal, resampling/dropouts, session files.

Pure NumPy (float64) apart from the comparison with tracking.py (the host geometry itself:
tests/test_geometry_np.py).
"""

import json
import math

import jax
import numpy as np
import pytest

from bodiff_jax.geometry import geometry_np as gnp
from bodiff_jax.geometry import skeleton as sk
from bodiff_jax.geometry import tracking
from bodiff_jax import vr
from bodiff_jax.vr import records, session
from bodiff_jax.vr import synthetic as vsyn

TRACKED = list(sk.TRACKED_JOINTS)
# float64 chains of a few 3x3 products and quaternion <-> matrix conversions: ~1e-15 each;
# 1e-10 leaves room for positions of a few metres and ill-conditioned slerp weights.
TIGHT = 1e-10


def _random_poses(rng, n=40):
    """Random device poses in OpenXR: positions (n, 3, 3), wxyz quats (n, 3, 4)."""
    p = rng.uniform(-2, 2, size=(n, 3, 3))
    q = rng.normal(size=(n, 3, 4))
    return p, q / np.linalg.norm(q, axis=-1, keepdims=True)


def _xr_to_unity(p, q_wxyz):
    """The textbook OpenXR -> Unity conversion, written independently of vr.py:
    mirror Z: p (x, y, -z), quaternion (x, y, z, w) -> (-x, -y, z, w)."""
    pu = p * np.array([1, 1, -1])
    w, x, y, z = np.moveaxis(q_wxyz, -1, 0)
    return pu, np.stack([w, -x, -y, z], -1)


def _xr_to_ros(p, q_wxyz):
    """OpenXR (X right, Y up, Z back) -> ROS-like (X forward, Y left, Z up): a proper
    rotation C with C @ (0,0,-1) = (1,0,0), C @ (0,1,0) = (0,0,1), C @ (1,0,0) = (0,-1,0)."""
    C = np.array([[0.0, 0, -1], [-1, 0, 0], [0, 1, 0]])
    R = gnp.quaternion_to_matrix(q_wxyz)
    return p @ C.T, gnp.matrix_to_quaternion(C @ R @ C.T)


# ----------------------------------------------------------------------------- conventions


def test_openxr_unity_generic_map_to_the_same_training_signal():
    rng = np.random.default_rng(2)
    p, q = _random_poses(rng)
    cal = vr.Calibration(scale=0.9, yaw=0.4, translation=(0.1, -0.2, 0.0), floor=0.05)
    joints = {}
    xr = vr.DeviceAdapter(vr.convention("openxr"), calibration=cal)
    joints["openxr"] = xr.joints_from_devices(p, q)
    pu, qu = _xr_to_unity(p, q)
    unity = vr.DeviceAdapter(vr.convention("unity"), calibration=cal)
    joints["unity"] = unity.joints_from_devices(pu, qu)
    gen = vr.DeviceAdapter(vr.convention("generic", up="+y", forward="-z"), calibration=cal)
    joints["generic_xr"] = gen.joints_from_devices(p, q)
    pr, qr = _xr_to_ros(p, q)
    ros = vr.DeviceAdapter(vr.convention("generic", up="+z", forward="+x"), calibration=cal)
    joints["generic_ros"] = ros.joints_from_devices(pr, qr)
    R0, p0 = joints["openxr"]
    for name, (R, pp) in joints.items():
        np.testing.assert_allclose(R, R0, atol=TIGHT, err_msg=name)
        np.testing.assert_allclose(pp, p0, atol=TIGHT, err_msg=name)
    # and the 54-D frames built from them agree too
    sig = {k: vr.TrackerSignal() for k in joints}
    for n in range(3):
        frames = {k: sig[k].push(R[n], pp[n]) for k, (R, pp) in joints.items()}
    for k, f in frames.items():
        np.testing.assert_allclose(f, frames["openxr"], atol=TIGHT, err_msg=k)


def test_quaternion_order_xyzw_and_wxyz_both_accepted():
    rng = np.random.default_rng(3)
    p, q = _random_poses(rng, 1)
    a = records.RecordParser(quat_order="xyzw").parse_record(
        {"t": 0, "head": {"p": p[0, 0].tolist(), "q": vr.quat_to_order(q[0, 0], "xyzw").tolist()}},
        "x")
    b = records.RecordParser(quat_order="wxyz").parse_record(
        {"t": 0, "head": {"p": p[0, 0].tolist(), "q": q[0, 0].tolist()}}, "x")
    c = records.RecordParser(quat_order="xyzw").parse_record(
        {"t": 0, "head": {"p": p[0, 0].tolist(), "q": dict(zip("wxyz", q[0, 0].tolist()))}}, "x")
    for s in (a, b, c):
        np.testing.assert_allclose(s[0].quat, q[0, 0], atol=TIGHT)
    assert vr.convention("openxr").quat_order == "xyzw"
    assert vr.convention("openxr", quat_order="wxyz").quat_order == "wxyz"


def test_device_to_joint_semantics_in_a_canonical_t_pose():
    """A user facing OpenXR -Z in a T-pose: the HMD at identity gives the SMPL head facing
    the training frame's canonical -Y; the reference T-pose renders to that HMD pose."""
    xr = vr.DeviceAdapter(vr.convention("openxr"))
    rot, pos = vr.reference_pose("T")
    p, q = xr.devices_from_joints(rot[TRACKED], pos[TRACKED])
    np.testing.assert_allclose(gnp.quaternion_to_matrix(q[0]), np.eye(3), atol=TIGHT)
    R, _ = xr.joints_from_devices(p, q)
    head_forward = R[0] @ np.array([0.0, 0, 1])  # SMPL +Z forward
    np.testing.assert_allclose(head_forward, vr.M_XR_TO_TRAIN @ np.array([0.0, 0, -1]), atol=TIGHT)
    np.testing.assert_allclose(head_forward, [0, -1, 0], atol=TIGHT)
    # HMD above the head joint and in front of it, controllers outside the wrists
    assert p[0, 1] > pos[15, 2] and p[0, 2] < 0
    assert p[1, 0] < -0.7 and p[2, 0] > 0.7  # left hand at OpenXR -X (the user's left)


@pytest.mark.parametrize("name", ["openxr", "unity", "generic", "smpl"])
def test_devices_from_joints_inverts_joints_from_devices(name):
    kw = {"up": "+z", "forward": "-y"} if name == "generic" else {}
    cal = vr.Calibration(scale=1.1, yaw=-2.0, translation=(0.3, 0.1, 0.0), floor=-0.2,
                         rot_offsets=((0.9, 0.1, 0.2, 0.3), (1, 0, 0, 0), (0.5, 0.5, 0.5, 0.5)))
    ad = vr.DeviceAdapter(vr.convention(name, **kw), calibration=cal)
    rng = np.random.default_rng(4)
    R = gnp.quaternion_to_matrix(rng.normal(size=(10, 3, 4)))
    pos = rng.normal(size=(10, 3, 3))
    p, q = ad.devices_from_joints(R, pos)
    R2, pos2 = ad.joints_from_devices(p, q)
    np.testing.assert_allclose(R2, R, atol=TIGHT)
    np.testing.assert_allclose(pos2, pos, atol=TIGHT)
    # with zero device offsets, positions_to_device maps the joints back onto the devices
    plain = vr.DeviceAdapter(vr.convention(name, **kw), calibration=cal,
                             device_to_joint=vr.DeviceToJoint(offsets=((0.0, 0.0, 0.0),) * 3))
    _, pos3 = plain.joints_from_devices(p, q)
    np.testing.assert_allclose(plain.positions_to_device(pos3), p, atol=TIGHT)


def test_bad_conventions_are_refused():
    with pytest.raises(ValueError, match="up and forward"):
        vr.convention("generic")
    with pytest.raises(ValueError, match="must differ"):
        vr.convention("generic", up="+y", forward="-y")
    with pytest.raises(ValueError, match="axis"):
        vr.convention("generic", up="+w", forward="+x")
    with pytest.raises(ValueError, match="convention must be"):
        vr.convention("steamvr-left")


# ----------------------------------------------------------------------------- calibration


@pytest.mark.parametrize("pose", ["T", "A"])
def test_calibration_recovers_scale_yaw_and_rotation_offsets(pose):
    """A user 1/0.9 times the default size, turned by 70 degrees, standing off-centre, wearing
    the devices rotated against the nominal mapping, holding a T/A-pose with 2 mm jitter."""
    scale, yaw = 0.9, math.radians(70.0)
    rng = np.random.default_rng(5)
    q_true = rng.normal(size=(3, 4)) * [1, 0.2, 0.2, 0.2] + [3, 0, 0, 0]
    q_true /= np.linalg.norm(q_true, axis=-1, keepdims=True)
    truth = vr.Calibration(scale=scale, yaw=yaw, translation=(0.0, 0.0, 0.0),
                           rot_offsets=tuple(map(tuple, q_true)))
    rot, pos = vr.reference_pose(pose)
    user = vr.DeviceAdapter(vr.convention("unity"), calibration=truth)
    p, q = user.devices_from_joints(rot[TRACKED], pos[TRACKED])
    p = p + np.array([1.5, 0.0, -0.7])  # standing off-centre (Unity X, Z horizontal)
    p = p + rng.normal(scale=0.002, size=(60, 3, 3))
    q = np.broadcast_to(q, (60, 3, 4))
    cal, report = vr.calibrate(vr.DeviceAdapter(vr.convention("unity")), p, q, pose=pose)
    # 2 mm jitter over 1.5 m of head height: the median's error is well under 0.1 %
    assert abs(cal.scale - scale) < 2e-3
    assert abs(math.degrees(cal.yaw) - math.degrees(yaw)) < 0.5  # 2 mm over a 1.4 m span
    for got, want in zip(cal.rot_offset_matrices, truth.rot_offset_matrices):
        assert np.degrees(np.arccos(np.clip((np.trace(got.T @ want) - 1) / 2, -1, 1))) < 0.5
    # the calibrated signal matches the reference pose (residual ~ the jitter)
    _, pp = vr.DeviceAdapter(vr.convention("unity"), calibration=cal).joints_from_devices(p, q)
    assert np.abs(pp.mean(0) - pos[TRACKED]).max() < 5e-3
    assert max(report["residual_m"].values()) < 5e-3
    # scale from the wrist span (T-pose) estimates the floor as well
    if pose == "T":
        cal2, _ = vr.calibrate(vr.DeviceAdapter(vr.convention("unity")), p + [0, 0.3, 0], q,
                               pose="T", scale_from="span")
        assert abs(cal2.scale - scale) < 5e-3
        assert abs(cal2.floor - 0.3) < 0.02  # 2 mm jitter on the span, times the head height


def test_calibration_refuses_a_moving_user_and_round_trips_as_json(tmp_path):
    rot, pos = vr.reference_pose("T")
    ad = vr.DeviceAdapter(vr.convention("openxr"))
    p, q = ad.devices_from_joints(rot[TRACKED], pos[TRACKED])
    p = p + np.linspace(0, 0.5, 30)[:, None, None] * np.array([1.0, 0, 0])
    with pytest.raises(vr.CalibrationError, match="stand still"):
        vr.calibrate(ad, p, np.broadcast_to(q, (30, 3, 4)))
    cal = vr.Calibration(scale=1.2, yaw=0.3, translation=(1, 2, 0), floor=0.1,
                         rot_offsets=((0, 1, 0, 0), (1, 0, 0, 0), (1, 0, 0, 0)))
    cal.save(tmp_path / "c.json", report={"x": 1})
    back = vr.Calibration.load(tmp_path / "c.json")
    assert back.scale == cal.scale and back.floor == cal.floor
    assert np.allclose(back.yaw, cal.yaw) and np.allclose(back.rot_offsets, cal.rot_offsets)
    assert 0.9 < vr.scale_for_height(1.75) < 1.0


# ----------------------------------------------------------------------------- 54-D signal


def test_tracker_signal_matches_tracking_sparse_signal():
    motion = vsyn.synthetic_motion(seed=1, seconds=0.5)
    with jax.enable_x64(True):
        ref = np.asarray(tracking.sparse_signal(motion["global_rotmats"], motion["positions"]))
    sig = vr.TrackerSignal()
    got = [sig.push(motion["global_rotmats"][n, TRACKED], motion["positions"][n, TRACKED])
           for n in range(motion["times"].shape[0])]
    assert got[0] is None
    np.testing.assert_allclose(np.stack(got[1:]), ref, atol=TIGHT)
    z = vr.TrackerSignal(first_frame="zero_velocity").push(
        motion["global_rotmats"][0, TRACKED], motion["positions"][0, TRACKED])
    np.testing.assert_allclose(z[18:36], np.tile([1, 0, 0, 0, 1, 0], 3), atol=TIGHT)
    np.testing.assert_allclose(z[45:], 0.0)


# ----------------------------------------------------------------------------- resampling


def _still_pose():
    rot, pos = vr.reference_pose("T")
    return vr.DeviceAdapter(vr.convention("openxr")).devices_from_joints(rot[TRACKED], pos[TRACKED])


def test_resampler_is_exact_at_60fps_and_interpolates_other_rates():
    rng = np.random.default_rng(6)
    # a smooth trajectory sampled at 90 Hz, resampled to 60: linear/slerp error O(h^2)
    t = np.arange(91) / 90.0
    pos = np.stack([np.sin(t), np.cos(t), t], -1)[:, None, :].repeat(3, 1)  # (N, 3, 3)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    q = np.concatenate([np.cos(t / 2)[:, None], np.sin(t / 2)[:, None] * axis], -1)
    q = q[:, None, :].repeat(3, 1)
    frames = vr.resample_arrays(t, pos, q, fps=60.0)
    assert [f.index for f in frames] == list(range(61))
    ft = np.array([f.t for f in frames])
    np.testing.assert_allclose(ft, np.arange(61) / 60.0, atol=1e-12)
    fp = np.stack([f.positions for f in frames])
    # chord error of a unit-speed circle at h = 1/90 s: h^2 / 8 = 1.5e-5 m
    np.testing.assert_allclose(fp[:, 0], np.stack([np.sin(ft), np.cos(ft), ft], -1), atol=2e-5)
    fq = np.stack([f.quats for f in frames])
    want = np.concatenate([np.cos(ft / 2)[:, None], np.sin(ft / 2)[:, None] * axis], -1)
    np.testing.assert_allclose(np.abs(np.sum(fq[:, 0] * want, -1)), 1.0, atol=1e-12)  # slerp exact
    assert all(np.all(f.status == vr.OK) for f in frames)
    # 60 Hz in: the samples come out unchanged
    t60 = np.arange(30) / 60.0
    frames = vr.resample_arrays(t60, pos[:30], q[:30], fps=60.0)
    np.testing.assert_array_equal(np.stack([f.positions for f in frames]), pos[:30])


def test_dropouts_are_interpolated_held_then_lost_and_said_so():
    p, q = _still_pose()
    n = 120
    t = np.arange(n) / 60.0
    pos = np.broadcast_to(p, (n, 3, 3)).copy()
    pos[:, 1, 0] += t  # the left hand moves
    quats = np.broadcast_to(q, (n, 3, 4)).copy()
    valid = np.ones((n, 3), bool)
    valid[30:42, 1] = False  # left: a 0.2 s gap
    valid[60:, 2] = False  # right: silent from 1 s on
    msgs = []
    frames = vr.resample_arrays(t, pos, quats, valid=valid, on_message=msgs.append)
    st = np.stack([f.status for f in frames])
    assert np.all(st[30:42, 1] == vr.INTERPOLATED) and np.all(st[:30, 1] == vr.OK)
    fp = np.stack([f.positions for f in frames])
    np.testing.assert_allclose(fp[30:42, 1], pos[30:42, 1], atol=TIGHT)  # linear motion: exact
    # right: ok within the normal gap (0.05 s = 3 frames), then held to 0.5 s, then lost
    assert np.all(st[60:62, 2] == vr.OK)
    assert np.all(st[63:89, 2] == vr.HELD) and np.all(st[91:, 2] == vr.LOST)
    np.testing.assert_allclose(fp[100, 2], pos[59, 2])  # holding the last good pose
    text = "\n".join(msgs)
    assert "left missing: interpolating" in text and "left tracked again" in text
    assert "right not tracked: holding" in text and "right lost" in text
    # live (no lookahead): the same left gap is held, not interpolated
    rs = vr.Resampler(fps=60.0)
    live = []
    for k in range(n):
        for d in range(3):
            ok = valid[k, d]
            rs.add(t[k], d, pos[k, d] if ok else None, quats[k, d] if ok else None)
        live += rs.frames()
    st_live = np.stack([f.status for f in live])
    assert len(live) == n and np.all(st_live[33:41, 1] == vr.HELD)


def test_out_of_order_timestamps_are_dropped_with_a_message():
    p, q = _still_pose()
    msgs = []
    rs = vr.Resampler(on_message=msgs.append)
    out = []
    for k, tk in enumerate([0.0, 1 / 60, 2 / 60, 1.5 / 60, 3 / 60, 3 / 60, 4 / 60]):
        for d in range(3):
            ok = rs.add(tk, d, p[d], q[d], where=f"line {k + 1}")
        out += rs.frames()
    out += rs.flush()
    assert rs.dropped_out_of_order == 6  # one late and one repeated time, for 3 devices
    assert any("line 4: head timestamp" in m and "out of order" in m for m in msgs)
    assert [f.index for f in out] == [0, 1, 2, 3, 4] and ok


def test_per_device_records_of_one_instant_make_one_frame():
    p, q = _still_pose()
    rs = vr.Resampler()
    rs.add(0.0, 0, p[0], q[0])
    rs.add(0.0, 1, p[1], q[1])
    assert rs.frames() == []  # right has not reported for t = 0 yet
    rs.add(0.0, 2, p[2], q[2])
    assert len(rs.frames()) == 1


# ----------------------------------------------------------------------------- session files


def test_session_files_round_trip_jsonl_csv_long_and_wide(tmp_path):
    motion = vsyn.synthetic_motion(seed=2, seconds=0.5)
    ad = vr.DeviceAdapter(vr.convention("openxr"))
    p, q = vsyn.device_poses_from_motion(ad, motion["global_rotmats"], motion["positions"])
    for layout in ("jsonl", "csv-long", "csv-wide"):
        path = tmp_path / f"s.{'csv' if layout.startswith('csv') else 'jsonl'}"
        session.write_session(path, motion["times"], p, q, quat_order="xyzw", layout=layout)
        frames = session.read_session(path, quat_order="xyzw")
        arr = session.frames_to_arrays(frames)
        np.testing.assert_allclose(arr["positions"], p, atol=TIGHT, err_msg=layout)
        np.testing.assert_allclose(np.abs(np.sum(arr["quats"] * q, -1)), 1.0, atol=TIGHT)


def test_malformed_lines_nan_poses_and_silent_devices_are_reported(tmp_path):
    p, q = _still_pose()
    rec = lambda t, **kw: json.dumps({"t": t, **{n: {"p": p[d].tolist(), "q": q[d].tolist()}
                                                 for d, n in enumerate(vr.DEVICES)}, **kw})
    lines = [rec(k / 60) for k in range(40)]
    lines[3] = '{"t": 0.05, "head": '  # truncated
    lines[5] = "[1, 2, 3]"
    lines[7] = rec(7 / 60, left={"p": [0, float("nan"), 0], "q": [1, 0, 0, 0]})  # JSON NaN
    lines[9] = rec(9 / 60, right={"p": [0, 0], "q": [1, 0, 0, 0]})
    lines[11] = rec(9.5 / 60)  # out of order: line 11 was at 10/60
    for k in range(20, 40):
        lines[k] = rec(k / 60, left=None)  # the left controller goes silent
    path = tmp_path / "bad.jsonl"
    path.write_text("\n".join(lines) + "\nnot json at all\n")
    msgs = records.Messages()
    frames = session.read_session(path, messages=msgs)
    text = "\n".join(msgs.lines)
    assert f"{path}:4: malformed JSON" in text
    assert f"{path}:6: expected a JSON object" in text
    assert f"{path}:8: left has a NaN" in text
    assert f"{path}:10: right: 'p' must be a list of 3 numbers" in text
    assert f"{path}:41: malformed JSON" in text
    assert "left not tracked" in text and "left lost" not in text  # 20 frames < 0.5 s
    assert f"{path}:12: head timestamp" in text and "out of order" in text
    assert len(frames) == 40  # every grid frame up to t = 39/60: the bad lines are bridged
    st = np.stack([f.status for f in frames])
    assert st[-1, 1] == vr.HELD and st[-1, 0] == vr.OK
    assert "malformed lines" in msgs.summary()
