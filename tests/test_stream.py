"""`bodiff stream`: the pipeline core, the command in-process and as a subprocess, the output
formats, UDP, and how bad input is reported.

A tiny random-init DiT with 4 respaced steps (3 official reverse steps) keeps it fast; every
in-process run shares one compiled Streamer program (same static options).
"""

import io
import json
import math
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from bodiff_jax.geometry import skeleton as sk
from bodiff_jax.geometry import tracking
from bodiff_jax import vr
from bodiff_jax.commands import stream
from bodiff_jax.vr import records, session
from bodiff_jax.vr import synthetic as vsyn
from bodiff_jax.vr.pipeline import StreamPipeline, run_frames
from bodiff_jax.vr.sinks import read_npy_stream
from bodiff_jax.vr.sources import parse_host_port

STEPS = 4
TRACKED = list(sk.TRACKED_JOINTS)
# The device poses are written with repr() (exact) and mapped in float64: the streamed signal
# equals tracking.sparse_signal of the motion up to float64 round-off of a few 3x3 products.
SIGNAL_TOL = 1e-9
REPO = Path(__file__).resolve().parents[1]


class FakeStreamer:
    """Records the pushed frames and answers the rest pose (identity local rotations)."""

    def __init__(self):
        self.pushed = []

    def push(self, frame):
        self.pushed.append(np.asarray(frame, np.float64))
        return np.tile([1.0, 0, 0, 0, 1, 0], (22, 1))

    def reset(self):
        pass


@pytest.fixture(scope="module")
def tiny():
    from bodiff_jax import models
    from bodiff_jax.models import DiTConfig

    cfg = DiTConfig.tiny()
    return models.init_params(jax.random.key(0), cfg), cfg


@pytest.fixture(scope="module")
def motion():
    return vsyn.synthetic_motion(seed=3, seconds=0.5)  # 30 frames at 60 fps


def _adapter(name, calibration=None):
    kw = {"up": "+z", "forward": "+x"} if name == "generic" else {}
    return vr.DeviceAdapter(vr.convention(name, **kw), calibration=calibration)


def _session_lines(adapter, motion, digits=None):
    p, q = vsyn.device_poses_from_motion(adapter, motion["global_rotmats"], motion["positions"])
    return session.session_jsonl_lines(motion["times"], p, q, quat_order=adapter.convention.quat_order,
                                  digits=digits)


def _stream_lines(lines, pipeline, *, lookahead=0.0):
    parser = records.RecordParser(quat_order=pipeline.adapter.convention.quat_order)
    rs = vr.Resampler(lookahead=lookahead)
    frames = []
    for n, line in enumerate(lines):
        frames += session.feed(rs, parser.parse_json(line, f"line {n + 1}"))
    frames += rs.flush()
    return run_frames(pipeline, frames)


def _gt_sparse(motion):
    with jax.enable_x64(True):
        return np.asarray(tracking.sparse_signal(motion["global_rotmats"], motion["positions"]))


@pytest.mark.parametrize("name", ["openxr", "unity", "generic", "smpl"])
def test_streamed_signal_is_the_sparse_signal_of_the_motion(name, motion):
    cal = vr.Calibration(scale=0.95, yaw=0.3, translation=(0.2, -0.1, 0.0))
    ad = _adapter(name, cal)
    fake = FakeStreamer()
    recs = _stream_lines(_session_lines(ad, motion), StreamPipeline(fake, ad))
    gt = _gt_sparse(motion)
    assert [r.frame for r in recs] == list(range(1, gt.shape[0] + 1))  # frame 0: no velocity
    np.testing.assert_allclose(np.stack(fake.pushed), gt.astype(np.float32), atol=1e-6)
    np.testing.assert_allclose(np.stack([r.sparse for r in recs]), gt, atol=SIGNAL_TOL)
    assert all(np.all(r.status == vr.OK) for r in recs)


def test_streamed_poses_equal_a_direct_streamer_run(tiny, motion):
    """Streamer is causal (each pose = the last frame of its own window), so it is not
    sample_sequence at stride 1 (which averages all overlapping windows); the stream's poses
    are compared with a Streamer fed tracking.sparse_signal of the ground truth directly."""
    from bodiff_jax.inference.streamer import Streamer

    params, cfg = tiny
    make = lambda: Streamer(params, cfg, steps=STEPS, key=jax.random.key(7))
    ad = _adapter("unity", vr.Calibration(scale=1.05, yaw=-1.0))
    recs = _stream_lines(_session_lines(ad, motion), StreamPipeline(make(), ad))
    direct = make()
    want = np.stack([np.asarray(direct.push(f)) for f in _gt_sparse(motion).astype(np.float32)])
    got = np.stack([r.local6d for r in recs])
    # float32 network on inputs that agree to ~1e-7 (float32 rounding of two float64
    # computations): 3 reverse steps move the output by a few ulps; 1e-4 leaves a margin
    np.testing.assert_allclose(got, want, atol=1e-4)
    # positions: FK of the decoded pose, head joint on the tracked head
    heads = np.stack([r.positions[sk.HEAD] for r in recs])
    np.testing.assert_allclose(heads, motion["positions"][1:, sk.HEAD], atol=1e-9)


def test_calibration_in_the_stream_recovers_the_user(motion):
    """1 s of T-pose, then the motion, from a user 1/0.9 the default size turned by 70 deg."""
    truth = vr.Calibration(scale=0.9, yaw=math.radians(70), translation=(0.4, 0.3, 0.0))
    user = _adapter("openxr", truth)
    rot, pos = vr.reference_pose("T")
    n0 = 60
    still = {"global_rotmats": np.broadcast_to(rot, (n0, 22, 3, 3)),
             "positions": np.broadcast_to(pos, (n0, 22, 3)), "times": np.arange(n0) / 60}
    p0, q0 = vsyn.device_poses_from_motion(user, still["global_rotmats"], still["positions"])
    p1, q1 = vsyn.device_poses_from_motion(user, motion["global_rotmats"], motion["positions"])
    times = np.concatenate([still["times"], (n0 + np.arange(len(p1))) / 60])
    lines = session.session_jsonl_lines(times, np.concatenate([p0, p1]), np.concatenate([q0, q1]),
                                   quat_order="xyzw")
    msgs = []
    pipe = StreamPipeline(FakeStreamer(), _adapter("openxr"), calibrate_seconds=1.0,
                                 on_message=msgs.append)
    recs = _stream_lines(lines, pipe)
    cal = pipe.adapter.calibration
    assert abs(cal.scale - 0.9) < 1e-9 and abs(cal.yaw - truth.yaw) < 1e-9  # exact input
    assert any("calibrated from" in m for m in msgs)
    assert len(recs) == n0 + len(p1) - 1  # the calibration frames are streamed too
    # the recovered calibration is the truth (translation included), so the signal of the
    # motion (from its second frame: the first one's velocity spans the T-pose -> motion jump)
    # is the motion's own; float64 of a few products, about 1e-15 relative
    sig = np.stack([r.sparse for r in recs[n0:]])
    np.testing.assert_allclose(sig, _gt_sparse(motion), atol=1e-7)


def test_command_subprocess_matches_the_in_process_core(tiny, motion, tmp_path):
    ad = _adapter("unity")
    lines = _session_lines(ad, motion)[:10]
    inp = tmp_path / "session.jsonl"
    inp.write_text("\n".join(lines) + "\n")
    out = tmp_path / "poses.jsonl"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run(
        [sys.executable, "-m", "bodiff_jax", "stream", "--random-tiny", "--input", str(inp),
         "--convention", "unity", "--steps", str(STEPS), "--out", str(out)],
        check=False, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    assert "9 poses; model mean" in proc.stderr
    got = [json.loads(s) for s in out.read_text().splitlines()]
    assert [g["frame"] for g in got] == list(range(1, 10))
    assert got[0]["status"] == {"head": "ok", "left": "ok", "right": "ok"}
    params, cfg = tiny
    from bodiff_jax.inference.streamer import Streamer

    pipe = StreamPipeline(Streamer(params, cfg, steps=STEPS, key=jax.random.key(0)), ad)
    recs = _stream_lines(lines, pipe, lookahead=0.5)
    # the command writes 6 decimals; float32 results agree to ~1e-6 between processes
    np.testing.assert_allclose(np.array([g["rot6d"] for g in got]),
                               np.stack([r.local6d for r in recs]), atol=2e-5)
    np.testing.assert_allclose(np.array([g["positions"] for g in got]),
                               np.stack([r.positions for r in recs]), atol=2e-5)


def _run_main(args, capsys, stdin_text=None, monkeypatch=None):
    if stdin_text is not None:
        monkeypatch.setattr(sys, "stdin", io.StringIO(stdin_text))
    rc = stream.main(["--random-tiny", "--steps", str(STEPS), *args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_npy_stream_output_in_device_frame_and_axis_angle(motion, tmp_path, capsys):
    ad = _adapter("smpl")
    inp = tmp_path / "s.jsonl"
    inp.write_text("\n".join(_session_lines(ad, motion)[:8]) + "\n")
    out = tmp_path / "poses.bin"
    rc, _, err = _run_main(["--input", str(inp), "--convention", "smpl", "--format", "npy-stream",
                            "--rotations", "aa", "--positions-frame", "device", "--out", str(out)],
                           capsys)
    assert rc == 0, err
    header, arr = read_npy_stream(out)
    assert header["record_floats"] == 1 + 1 + 3 + 1 + 66 + 66 + 2  # + dropped, input_lost
    assert header["version"] == 2 and np.all(arr["dropped"] == 0) and np.all(arr["input_lost"] == 0)
    assert arr["rot_aa"].shape == (7, 22, 3) and arr["positions"].shape == (7, 22, 3)
    np.testing.assert_array_equal(arr["frame"], np.arange(1, 8))
    np.testing.assert_allclose(arr["t"], np.arange(7) / 60, atol=1e-6)  # t - t0, float32
    assert np.all(arr["status"] == 0)
    # smpl convention, no calibration: the head joint lands on the tracked head (float32)
    np.testing.assert_allclose(arr["positions"][:, sk.HEAD],
                               motion["positions"][1:8, sk.HEAD], atol=1e-5)


def test_bad_input_on_stdin_is_reported_and_the_stream_goes_on(motion, capsys, monkeypatch):
    ad = _adapter("openxr")
    lines = _session_lines(ad, motion)
    recs = [json.loads(s) for s in lines]
    lines[2] = '{"t": 0.0333, "head": {"p": [0, 1'  # truncated line 3
    recs[4]["left"]["p"][1] = float("nan")
    lines[4] = json.dumps(recs[4])  # NaN left on line 5
    lines[6] = json.dumps({**recs[5], "t": recs[5]["t"] - 0.001})  # out of order on line 7
    for k in range(10, 30):
        recs[k]["right"] = None  # the right controller goes silent from line 11
        lines[k] = json.dumps(recs[k])
    rc, out, err = _run_main(["--quiet"], capsys, "\n".join(lines) + "\n", monkeypatch)
    assert rc == 0 and "poses" in err  # --quiet keeps the summary
    rc, out, err = _run_main(["--latency-every", "10"], capsys, "\n".join(lines) + "\n",
                             monkeypatch)
    assert rc == 0
    assert "stdin:3: malformed JSON" in err
    assert "stdin:5: left has a NaN" in err
    assert "stdin:7: head timestamp" in err and "out of order" in err
    assert "right not tracked: holding its last pose" in err
    assert "frame 10: model" in err  # the running latency line
    got = [json.loads(s) for s in out.splitlines()]
    assert len(got) == 29  # every frame from 1 on: the bad lines are held over
    assert got[-1]["status"]["right"] == "held" and got[-1]["status"]["head"] == "ok"
    assert all(np.all(np.isfinite(g["rot6d"])) for g in got)


def test_udp_input_end_to_end(motion, capsys, monkeypatch):
    lines = _session_lines(_adapter("openxr"), motion)[:6]
    real = stream.UdpSource

    def preloaded(spec, **kw):  # bind, then queue the datagrams before the command reads
        src = real(spec, **kw)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for ln in lines[:3]:
                s.sendto(ln.encode(), src.address)
            s.sendto(("\n".join(lines[3:])).encode(), src.address)  # several lines in one
            s.sendto(b"\xff\xfe", src.address)
        return src

    monkeypatch.setattr(stream, "UdpSource", preloaded)
    # queued before the command reads: all due at once, so --overload queue to get every pose
    rc, out, err = _run_main(["--udp", "127.0.0.1:0", "--idle-timeout", "0.5", "--overload",
                              "queue"], capsys)
    assert rc == 0, err
    assert len(out.splitlines()) == 5 and "not UTF-8" in err and "no datagram for 0.5 s" in err
    assert "listening on udp 127.0.0.1:" in err and "loopback only" in err


def test_udp_refuses_non_loopback_hosts(capsys):
    with pytest.raises(ValueError, match="not a loopback address"):
        parse_host_port("0.0.0.0:9000")
    with pytest.raises(ValueError, match="HOST:PORT"):
        parse_host_port("9000")
    assert parse_host_port("0.0.0.0:9000", allow_remote=True) == ("0.0.0.0", 9000)
    rc = stream.main(["--random-tiny", "--udp", "0.0.0.0:9000"])
    assert rc == 2 and "--allow-remote" in capsys.readouterr().err


def test_synthetic_replay_with_a_gif(tmp_path, capsys):
    gif = tmp_path / "s.gif"
    rc, out, err = _run_main(["--synthetic", "--synthetic-seed", "1", "--synthetic-seconds",
                              "0.5", "--convention", "generic", "--up", "z", "--forward", "x", "--gif", str(gif),
                              "--gif-frames", "4", "--max-frames", "12"], capsys)
    assert rc == 0, err
    assert len(out.splitlines()) == 12 and gif.stat().st_size > 0


def test_mode_sets_the_preset_and_streams(capsys):
    args = stream._parser().parse_args(["--random-tiny", "--steps", "50", "--mode", "fast-bf16"])
    stream.apply_mode(args)  # the preset replaces the step settings given beside it
    assert (args.steps, args.warm_start, args.warm_start_frac, args.compute_dtype) == (
        10, True, 0.1, "bfloat16")  # fmt: skip
    rc, out, err = _run_main(["--synthetic", "--synthetic-seed", "2", "--synthetic-seconds", "0.3", "--mode", "fast",
                              "--max-frames", "5"], capsys)  # fmt: skip
    assert rc == 0, err
    assert len(out.splitlines()) == 5 and "steps 10, warm start 0.1 (mode fast)" in err


def test_help_and_usage_errors(capsys):
    with pytest.raises(SystemExit) as e:
        stream.main(["--help"])
    assert e.value.code == 0 and "--convention" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        stream.main(["--random-tiny", "--convention", "generic"])
    assert "--up and --forward" in capsys.readouterr().err
