"""The bodiff_jax.vr package's streaming I/O parts: the
lines -> frames loop, the record loop, real-time pacing, synthetic input, atomic writers.

No model: a fake streamer answers the rest pose. Pure NumPy, a fraction of a second.
"""

import json
import os

import numpy as np
import pytest

from bodiff_jax.geometry import skeleton as sk
from bodiff_jax import vr
from bodiff_jax.vr import pipeline, records, session, sinks, sources, synthetic


class FakeStreamer:
    """Answers the rest pose (identity local rotations); counts resets."""

    def __init__(self):
        self.resets = 0

    def push(self, frame):
        return np.tile([1.0, 0, 0, 0, 1, 0], (22, 1))

    def reset(self):
        self.resets += 1


@pytest.fixture(scope="module")
def motion():
    return synthetic.synthetic_motion(seed=4, seconds=0.5)  # 30 frames at 60 fps


def test_device_frames_sniffs_the_format_and_matches_read_session(motion, tmp_path):
    ad = vr.DeviceAdapter(vr.convention("unity"))
    p, q = synthetic.device_poses_from_motion(ad, motion["global_rotmats"], motion["positions"])
    p = p.copy()
    p[8:14, 2] = np.nan  # the right controller drops out for 0.1 s
    path = tmp_path / "s.csv"
    session.write_session(path, motion["times"], p, q, layout="csv-wide")
    want = session.frames_to_arrays(session.read_session(path, max_gap=0.5))
    parser = records.RecordParser()
    rs = vr.Resampler(lookahead=0.5, max_gap=0.5)
    with open(path, newline="") as fh:  # "auto": the header line is not JSON, so CSV
        frames = list(sources.device_frames(records.numbered_lines(fh, "s"), parser, rs))
    got = session.frames_to_arrays(frames)
    assert got.keys() == want.keys()
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert np.any(got["status"][:, 2] != vr.OK)  # the dropout is flagged, not skipped


def test_stream_records_stops_at_max_records_and_finishes_otherwise(motion):
    ad = vr.DeviceAdapter(vr.convention("smpl"))
    p, q = synthetic.device_poses_from_motion(ad, motion["global_rotmats"], motion["positions"])
    frames = vr.resample_arrays(motion["times"], p, q)
    pipe = pipeline.StreamPipeline(FakeStreamer(), ad)
    got = list(pipeline.stream_records(pipe, frames, max_records=5))
    assert [r.frame for r in got] == [1, 2, 3, 4, 5]  # frame 0 has no velocity: no pose
    msgs = []
    calibrating = pipeline.StreamPipeline(FakeStreamer(), ad, calibrate_seconds=10.0,
                                          on_message=msgs.append)
    assert list(pipeline.stream_records(calibrating, frames)) == []
    assert any("input ended while calibrating" in m for m in msgs)  # finish() ran


def test_realtime_pacer_sleeps_until_each_frame_is_due(monkeypatch):
    clock = {"now": 100.0}
    slept = []

    def sleep(s):
        slept.append(s)
        clock["now"] += s

    monkeypatch.setattr(sources.time, "perf_counter", lambda: clock["now"])
    monkeypatch.setattr(sources.time, "sleep", sleep)
    pacer = sources.RealtimePacer()
    pacer.wait(5.0)  # the first frame passes at once
    clock["now"] += 0.004  # 4 ms of work
    pacer.wait(5.0 + 1 / 60)
    clock["now"] += 0.1  # late: no sleep
    pacer.wait(5.0 + 2 / 60)
    # sums of a few float64 seconds near 100: ~1e-14 of round-off
    np.testing.assert_allclose(slept, [1 / 60 - 0.004], atol=1e-12)


def test_synthetic_session_lines_start_with_the_calibration_pose():
    ad = vr.DeviceAdapter(vr.convention("smpl"))
    plain = synthetic.synthetic_session_lines(ad, seed=2, seconds=0.5)
    lines = synthetic.synthetic_session_lines(ad, seed=2, seconds=0.5, calibration_seconds=0.3,
                                              calibration_pose="T")
    n0 = 30  # ceil((0.3 + 0.2) s * 60)
    assert len(lines) == len(plain) + n0
    _, pos = vr.reference_pose("T")
    head = json.loads(lines[n0 - 1])["head"]["p"]
    # written with 7 decimals (digits=7): half a unit in the last place
    np.testing.assert_allclose(head, pos[sk.HEAD], atol=5e-8)
    assert json.loads(lines[n0])["t"] == pytest.approx(n0 / 60)


def test_writers_are_atomic_and_leave_no_temporary_files(motion, tmp_path):
    ad = vr.DeviceAdapter(vr.convention("openxr"))
    p, q = synthetic.device_poses_from_motion(ad, motion["global_rotmats"], motion["positions"])
    session.write_session(tmp_path / "s.jsonl", motion["times"], p, q)
    vr.Calibration(scale=1.1).save(tmp_path / "cal.json", report={"frames": 3})
    with pytest.raises(ValueError, match="layout"):
        session.write_session(tmp_path / "bad.csv", motion["times"], p, q, layout="tsv")
    assert sorted(os.listdir(tmp_path)) == ["cal.json", "s.jsonl"]
    assert vr.Calibration.load(tmp_path / "cal.json").scale == 1.1
    assert json.loads((tmp_path / "cal.json").read_text())["report"] == {"frames": 3}


def test_npy_stream_round_trips_through_the_sink(motion):
    import io

    ad = vr.DeviceAdapter(vr.convention("smpl"))
    p, q = synthetic.device_poses_from_motion(ad, motion["global_rotmats"], motion["positions"])
    recs = pipeline.run_frames(pipeline.StreamPipeline(FakeStreamer(), ad),
                               vr.resample_arrays(motion["times"][:6], p[:6], q[:6]))
    buf = io.BytesIO()
    conv = sinks.RecordConverter("6d", "training", lambda: ad)
    w = sinks.NpyStreamWriter(buf, conv, meta={"fps": 60.0})
    for r in recs:
        w.write(r)
    header, arr = sinks.read_npy_stream(buf.getvalue() + b"\0\0")  # a truncated record: ignored
    assert header["fps"] == 60.0 and arr["rot6d"].shape == (5, 22, 6)
    # float32 storage of metre-sized positions: ~6e-8 relative
    np.testing.assert_allclose(arr["positions"], np.stack([r.positions for r in recs]), atol=1e-6)
