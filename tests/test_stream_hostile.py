"""`bodiff stream` under hostile input and overload: no record can stop or hang the stream
(wild timestamps, out-of-range values), the idle timeout always fires, overload is dropped by a
stated policy and counted apart from tracking loss, and a seeded fuzz through the real UDP
path (a short one here; the long one under the `fuzz` marker: `pytest -m fuzz`).

Seeds: BODIFF_FUZZ_SEED overrides the fixed default; every fuzz failure message names it.
"""

from __future__ import annotations

import io
import json
import os
import random
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from test_stream import STEPS, FakeStreamer, _adapter, _session_lines

from bodiff_jax import vr
from bodiff_jax.commands import stream
from bodiff_jax.vr import pipeline, records, resample, sources
from bodiff_jax.vr import synthetic as vsyn

REPO = Path(__file__).resolve().parents[1]
# A safety bound on joins, not a timing assertion: the runs below finish in a few seconds;
# a hang (the reported endless loop) is what exceeds it.
HANG_S = 120.0


@pytest.fixture(scope="module")
def long_motion():
    return vsyn.synthetic_motion(seed=5, seconds=4.0)  # 240 frames at 60 fps


def _lines(motion, n=None):
    lines = _session_lines(_adapter("openxr"), motion, digits=6)
    return lines if n is None else lines[:n]


def _wild(line: str, t) -> str:
    """The record of `line` with time t and a NaN head: the record of the report."""
    rec = json.loads(line)
    rec["t"] = t
    rec["head"]["p"] = [float("nan")] * 3
    return json.dumps(rec)


def _frames(lines, **kw):
    parser = records.RecordParser(quat_order="xyzw", messages=records.Messages())
    rs = vr.Resampler(**kw)
    return list(sources.device_frames(((ln, f"line {n + 1}") for n, ln in enumerate(lines)),
                                      parser, rs, fmt="jsonl")), parser.messages


def _in_thread(fn, *args):
    """fn(*args) on a thread, joined within HANG_S; returns its result (a hang fails)."""
    out: dict = {}

    def run():
        try:
            out["value"] = fn(*args)
        except BaseException as err:  # re-raised below
            out["error"] = err

    th = threading.Thread(target=run, daemon=True)
    th.start()
    th.join(HANG_S)
    assert not th.is_alive(), f"{fn.__name__} did not return within {HANG_S:g} s (a hang)"
    if "error" in out:
        raise out["error"]
    return out["value"]


# -- the reported bug and the timestamp guard

@pytest.mark.parametrize("t", [1e308, -1e308, 1e12, 5e3, -40.0])
def test_one_wild_timestamp_after_84_frames_costs_no_frame(long_motion, t):
    lines = _lines(long_motion)
    hostile = lines[:84] + [_wild(lines[84], t)] + lines[84:]
    frames, msgs = _in_thread(_frames, hostile)
    assert [f.index for f in frames] == list(range(len(lines)))  # every frame, no restart
    assert not any(f.restart for f in frames)
    assert msgs.counts["implausible timestamps"] == 1, msgs.lines
    assert not any("restarting the frame grid" in m for m in msgs.lines)


def test_the_resampler_alone_refuses_a_time_that_is_no_clock():
    rs = vr.Resampler()
    one = (np.zeros(3), np.array([1.0, 0, 0, 0]))
    for d in range(3):
        rs.add(0.0, d, *one)
    for t in (1e308, float("inf"), float("nan")):
        assert rs.add(t, 0, *one) is False
    assert rs.dropped_bad_time == 3 and rs.clock == 0.0
    for d in range(3):
        rs.add(1 / 60, d, *one)
    assert [f.index for f in rs.frames()] == [0, 1]  # every device reported for frame 1


def test_guard_confirms_a_real_clock_reset_and_a_pause():
    msgs = records.Messages()
    g = resample.TimestampGuard(max_step=0.25, confirm=3, on_message=msgs)
    admitted = [g.admit(k / 60, k) for k in range(20)]
    assert all(a == ([k], False) for k, a in enumerate(admitted))
    # the sender restarts its clock at 0: two records held, the third confirms a new grid
    assert g.admit(0.0, "a") == ([], False) and g.admit(1 / 60, "b") == ([], False)
    assert g.admit(2 / 60, "c") == (["a", "b", "c"], True)
    assert g.restarts == 1 and msgs.counts["clock jumps"] == 1
    # a 1 s pause (within restart_beyond): the held records resume the same grid
    base = 2 / 60 + 1.0
    assert g.admit(base, "d") == ([], False) and g.admit(base + 1 / 60, "e") == ([], False)
    assert g.admit(base + 2 / 60, "f") == (["d", "e", "f"], False)
    assert g.skipped == 0 and msgs.counts["input gaps"] == 1


def test_guard_counts_the_records_missing_from_the_input():
    msgs = records.Messages()
    g = resample.TimestampGuard(on_message=msgs)
    times = [k / 60 for k in range(30) if k not in (12, 13, 14, 20)]
    for t in times:
        g.admit(t, None)
        g.admit(t, None)  # per-device records of one instant are one record
    assert g.missing == 4 and msgs.counts["input gaps"] == 2
    # per-device records a few ms apart: each device's own steps are compared, no gap
    g = resample.TimestampGuard()
    for k in range(60):
        for d in range(3):
            g.admit(k / 60 + d * 0.004, None, key=d)
    assert g.missing == 0
    # a sender at random times (junk that passes the clock check) has no rate to miss
    rng = np.random.default_rng(0)
    g = resample.TimestampGuard()
    for t in np.sort(rng.uniform(0, 10, 200)):
        g.admit(float(t), None, key=1)
    assert g.missing == 0


def test_out_of_range_values_never_reach_the_model(long_motion):
    lines = _lines(long_motion, 30)
    rec = json.loads(lines[10])
    rec["left"]["p"] = [1e308, 0, 0]  # finite, but a product with it overflows
    lines[10] = json.dumps(rec)
    rec = json.loads(lines[12])
    rec["right"]["q"] = [1e200, 1e200, 0, 0]  # its norm overflows
    lines[12] = json.dumps(rec)
    frames, msgs = _frames(lines)
    assert msgs.counts["malformed poses"] == 2, msgs.lines
    fake = FakeStreamer()
    recs = pipeline.run_frames(pipeline.StreamPipeline(fake, _adapter("openxr")), frames)
    assert len(recs) == 29 and all(np.all(np.isfinite(f)) for f in fake.pushed)


def test_reported_bug_end_to_end_on_stdin(long_motion, capsys, monkeypatch):
    lines = _lines(long_motion)
    hostile = lines[:84] + [_wild(lines[84], 1e308)] + lines[84:]
    monkeypatch.setattr(sys, "stdin", io.StringIO("\n".join(hostile) + "\n"))
    rc = _in_thread(stream.main, ["--random-tiny", "--steps", str(STEPS), "--latency-every", "0"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    got = [json.loads(s)["frame"] for s in cap.out.splitlines()]
    assert got == list(range(1, len(lines)))  # every frame from 1 on
    assert "timestamp 1e+308 s is beyond" in cap.err and "restarting" not in cap.err


def test_idle_timeout_fires_on_a_stdin_that_stays_open(long_motion, capsys, monkeypatch):
    r, w = os.pipe()
    with os.fdopen(w, "w") as wf:
        wf.write("\n".join(_lines(long_motion, 10)) + "\n")
        wf.flush()
        stdin = os.fdopen(r, "r")
        monkeypatch.setattr(sys, "stdin", stdin)
        # the write end stays open: only the idle timeout ends the stream
        rc = _in_thread(stream.main, ["--random-tiny", "--steps", str(STEPS),
                                      "--idle-timeout", "0.5"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert len(cap.out.splitlines()) == 9 and "no usable input for 0.5 s: stopping" in cap.err


def test_junk_does_not_keep_an_idle_udp_stream_alive():
    msgs = records.Messages()
    idle = sources.IdleClock(0.5)
    src = sources.UdpSource("127.0.0.1:0", idle=idle)
    stop = threading.Event()

    def junk():  # junk every 10 ms until the stream has stopped
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            while not stop.is_set():
                s.sendto(b'{"t": 1, "nothing": 0}', src.address)
                stop.wait(0.01)

    th = threading.Thread(target=junk, daemon=True)
    th.start()
    try:
        parser = records.RecordParser(messages=msgs)
        batches = sources.device_frame_batches(iter(src), parser, vr.Resampler(), fmt="jsonl",
                                               idle=idle, pending=src.pending)
        assert _in_thread(list, batches) == []
    finally:
        stop.set()
        th.join(HANG_S)
    assert msgs.counts["malformed lines"] > 0  # the junk was read, and did not count


# -- overload


def _grid_frames(motion, n):
    ad = _adapter("smpl")
    p, q = vsyn.device_poses_from_motion(ad, motion["global_rotmats"], motion["positions"])
    return vr.resample_arrays(motion["times"][:n], p[:n], q[:n]), ad


def test_skip_policy_keeps_the_newest_frame_and_counts_the_rest(long_motion):
    frames, ad = _grid_frames(long_motion, 12)
    batches = [frames[0:2], frames[2:3], frames[3:8], frames[8:9], frames[9:12]]
    said = []
    stats = pipeline.StreamStats()
    recs = list(pipeline.stream_batches(pipeline.StreamPipeline(FakeStreamer(), ad), batches,
                                        policy="skip", stats=stats, on_message=said.append))
    assert [r.frame for r in recs] == [1, 2, 7, 8, 11]  # the newest of each batch
    assert [r.dropped for r in recs] == [1, 1, 5, 5, 7] and stats.dropped == 7
    assert stats.due == 12 and stats.max_backlog == 5
    assert len(said) == 3 and all(m.startswith("overload:") for m in said)
    # the signal still saw the dropped frames: the velocity part of frame 7 is 6 -> 7's
    queued = list(pipeline.stream_batches(pipeline.StreamPipeline(FakeStreamer(), ad), batches,
                                          policy="queue"))
    assert [r.frame for r in queued] == list(range(1, 12))
    np.testing.assert_array_equal(recs[2].sparse, queued[6].sparse)
    two = list(pipeline.stream_batches(pipeline.StreamPipeline(FakeStreamer(), ad), batches,
                                       policy="skip", keep=2))
    assert [r.frame for r in two] == [1, 2, 6, 7, 8, 10, 11]  # the newest 2 of each batch


def test_a_gap_in_the_input_is_not_overload(long_motion):
    lines = _lines(long_motion, 60)
    del lines[20:32]  # 0.2 s without a record: the next one makes 13 frames due at once
    parser = records.RecordParser(quat_order="xyzw", messages=records.Messages())
    batches = list(sources.device_frame_batches(
        ((ln, f"line {n}") for n, ln in enumerate(lines)), parser, vr.Resampler(), fmt="jsonl",
        pending=lambda: False))
    assert max(len(b) for b in batches) == 13
    stats = pipeline.StreamStats()
    recs = list(pipeline.stream_batches(pipeline.StreamPipeline(FakeStreamer(), _adapter(
        "openxr")), batches, policy="skip", keep=1, stats=stats))
    assert stats.dropped == 0 and [r.frame for r in recs] == list(range(1, 60))


def test_overload_over_udp_is_reported_apart_from_tracking_loss(long_motion, capsys,
                                                                 monkeypatch, tmp_path):
    lines = _lines(long_motion, 60)
    for k in range(20, 60):  # the right controller is not tracked from frame 20
        rec = json.loads(lines[k])
        rec["right"] = None
        lines[k] = json.dumps(rec)
    del lines[40:43]  # three records never sent: an input gap
    real = stream.UdpSource

    def preloaded(spec, **kw):  # everything waits before the command reads: an overload
        src = real(spec, **kw)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for ln in lines:
                s.sendto(ln.encode(), src.address)
        return src

    monkeypatch.setattr(stream, "UdpSource", preloaded)
    out = tmp_path / "poses.jsonl"
    rc = _in_thread(stream.main, ["--random-tiny", "--steps", str(STEPS), "--udp", "127.0.0.1:0",
                                  "--idle-timeout", "0.5", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    got = [json.loads(s) for s in out.read_text().splitlines()]
    assert "overload policy: skip" in err and "overload: " in err
    assert "3 input record(s) missing" in err and "not tracking loss" in err
    assert "right not tracked: holding" in err  # tracking loss, said as such
    summary = next(ln for ln in err.splitlines() if " poses; " in ln)
    dropped = got[-1]["dropped"]
    # 60 - 3 records sent, read in batches of up to sources.MAX_DRAIN: all but a few dropped
    # the grid has a frame for each of the 60 instants (the 3 unsent ones held): each one is
    # a pose or a dropped frame, and most were dropped (they all waited at once)
    assert dropped > 30 and len(got) + dropped == 60, (len(got), dropped)
    assert f"{dropped} frames dropped (overload" in summary and got[-1]["input_lost"] == 3


# -- the fuzz through the real UDP path


def _pose(rng: random.Random):
    return {"p": [rng.uniform(-1, 1), rng.uniform(0, 2), rng.uniform(-1, 1)],
            "q": [0.0, 0.0, 0.0, 1.0]}


def hostile_datagram(rng: random.Random, valid: str, t_last: float) -> bytes:
    """One hostile datagram (seeded by rng) near a valid record `valid` whose time is t_last.
    Its timestamps are never a small step ahead of t_last: such a forged record is a real
    one as far as any check can tell (see `resample.TimestampGuard`)."""
    kind = rng.randrange(14)
    rec = json.loads(valid)
    if kind == 0:  # random bytes
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 400)))
    if kind == 1:  # truncated JSON
        return valid[: rng.randrange(1, len(valid))].encode()
    if kind == 2:  # oversized JSON, 5-15 KB (a record is ~400 B; a few of these queued must
        # not fill a default 208 KiB socket buffer where the 4 MiB asked for is refused)
        return json.dumps({"t": t_last, "head": [0.5] * rng.randrange(1000, 3000)}).encode()
    if kind == 3:  # wrong types
        return json.dumps(rng.choice([
            [1, 2, 3], "text", 42, None, True, {"t": "soon", "head": _pose(rng)},
            {"t": True, "head": _pose(rng)}, {"t": [t_last], "head": _pose(rng)},
            {"t": t_last, "head": "up", "left": 7, "right": [1, 2]},
            {"t": t_last, "head": {"p": "x", "q": 5}}, {"t": t_last, "device": 3},
            {"t": t_last, "device": "foot", "p": [0, 0, 0], "q": [0, 0, 0, 1]},
            {"t": {"s": 1}, "left": {"p": [None, 1, 2], "q": [0, 0, 0, 1]}}])).encode()
    if kind in (4, 5, 6):  # wild times on an otherwise valid record
        rec["t"] = rng.choice([float("nan"), float("inf"), -float("inf"), 1e308, -1e308,
                               -rng.uniform(1, 1e6), t_last + rng.uniform(1, 1e6),
                               t_last - rng.uniform(0.02, 100), t_last, 1e300 * rng.random()])
        if rng.random() < 0.5:
            rec["head"]["p"] = [float("nan")] * 3
        return json.dumps(rec).encode()  # NaN / Infinity tokens, as some senders write
    if kind == 7:  # 1e309 and friends in the text (json parses them as inf)
        return valid.replace(f'"t": {json.loads(valid)["t"]!r}', '"t": 1e309', 1).encode()
    if kind == 8:  # missing devices and fields
        return json.dumps(rng.choice([
            {"t": t_last, "head": rec["head"]}, {"t": t_last}, {}, {"head": rec["head"]},
            {"t": t_last, "device": "left"}, {"t": t_last, "left": {"tracked": False}}])).encode()
    if kind == 9:  # deep nesting
        depth = rng.choice([50, 3000])  # 3,000 deep: 6 KB as brackets, 21 KB as objects
        return ("[" * depth + "]" * depth).encode() if rng.random() < 0.5 else (
            '{"t": 0, "head": ' + '{"a": ' * depth + "1" + "}" * depth + "}").encode()
    if kind == 10:  # huge numbers
        return ('{"t": ' + "9" * rng.randrange(21, 5000) + ', "head": [0,0,0,0,0,0,1]}').encode()
    if kind == 11:  # out-of-range values at a repeated time
        rec["t"] = t_last
        rec["left"]["p"] = [1e308, -1e308, 0]
        rec["right"]["q"] = [1e200, 1e200, 0, 0] if rng.random() < 0.5 else [0, 0, 0, 0]
        return json.dumps(rec).encode()
    if kind == 12:  # not UTF-8
        return b'{"t": 1, "head": "\xff\xfe"}'
    lines = [valid, valid[:20], "{}"]  # several lines in one datagram, one of them a repeat
    rng.shuffle(lines)
    return "\n".join(lines).encode()


def send_fuzz(address, valid_lines, hostile: int, seed: int, *, fps: float = 60.0,
              on_tick=None) -> None:
    """Sends the valid records at their real-time rate, `hostile` hostile datagrams spread
    between them (seeded), from a fresh socket."""
    rng = random.Random(seed)
    per_gap = [0] * len(valid_lines)
    for _ in range(hostile):
        per_gap[rng.randrange(1, len(valid_lines))] += 1
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        start = time.perf_counter()
        for k, line in enumerate(valid_lines):
            t_last = json.loads(valid_lines[max(k - 1, 0)])["t"]
            for _ in range(per_gap[k]):
                s.sendto(hostile_datagram(rng, valid_lines[max(k - 1, 0)], t_last), address)
            delay = start + k / fps - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            s.sendto(line.encode(), address)
            if on_tick is not None:
                on_tick(k)


def _seed() -> int:
    return int(os.environ.get("BODIFF_FUZZ_SEED", "20261218"))


def _check_counts(err, seed):
    """With no datagram dropped by the kernel every valid record arrived: hostile ones must
    not be counted as records missing from the input (a false gap report)."""
    summary = next(ln for ln in err.splitlines() if " poses; " in ln)
    if " 0 datagrams dropped by the kernel" in summary:
        assert " 0 input records missing" in summary, f"seed {seed}: {summary}"


def _check_poses(frames_out, n_valid, seed, err):
    want = set(range(1, n_valid))  # frame 0 never has a pose (no velocity yet)
    got = want & set(frames_out)
    # the bar the stream is held to: a pose for at least 99 % of the valid frames
    assert len(got) >= 0.99 * n_valid, (
        f"seed {seed}: poses for {len(got)} of {n_valid} valid frames; missing "
        f"{sorted(want - got)[:20]}...\n{err[-3000:]}")


def test_fuzz_short_through_udp(long_motion, capsys, monkeypatch, tmp_path):
    """A few hundred hostile datagrams among 240 valid frames at 60 Hz (4 s)."""
    seed = _seed()
    lines = _lines(long_motion)
    started = threading.Event()
    box: dict = {}

    class Listening(sources.UdpSource):
        def __iter__(self):
            box["address"] = self.address
            started.set()
            yield from super().__iter__()

    monkeypatch.setattr(stream, "UdpSource", Listening)
    out = tmp_path / "poses.jsonl"
    result: dict = {}

    def command():
        result["rc"] = stream.main([
            "--random-tiny", "--steps", str(STEPS), "--udp", "127.0.0.1:0", "--idle-timeout",
            "1.0", "--overload", "queue", "--out", str(out), "--latency-every", "0"])

    th = threading.Thread(target=command, daemon=True)
    th.start()
    assert started.wait(HANG_S), "the command never started listening"
    send_fuzz(box["address"], lines, 400, seed)
    th.join(HANG_S)
    err = capsys.readouterr().err
    assert not th.is_alive(), f"seed {seed}: no exit at the idle timeout\n{err[-2000:]}"
    assert result.get("rc") == 0, f"seed {seed}: {err[-2000:]}"
    assert "no usable record for 1 s" in err or "no datagram for 1 s" in err
    frames_out = [json.loads(s)["frame"] for s in out.read_text().splitlines()]
    _check_poses(frames_out, len(lines), seed, err)
    _check_counts(err, seed)


def _rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


@pytest.mark.fuzz
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc for the RSS")
def test_fuzz_10000_hostile_datagrams_through_bodiff_stream(tmp_path):
    """10,000 hostile datagrams among 3,600 valid frames at 60 Hz (1 minute) sent to
    `bodiff stream --udp` in a subprocess: poses, a clean exit at the idle timeout, and an RSS
    that does not grow between the first quarter and the end."""
    seed = _seed()
    motion = vsyn.synthetic_motion(seed=6, seconds=60.0)
    lines = _lines(motion)
    out = tmp_path / "poses.jsonl"
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "bodiff_jax", "stream", "--random-tiny", "--mode", "fast",
         "--udp", "127.0.0.1:0", "--idle-timeout", "2", "--overload", "queue", "--out",
         str(out), "--latency-every", "600"],
        cwd=REPO, env=env, stderr=subprocess.PIPE, text=True)
    err_lines: list[str] = []
    listening = threading.Event()

    def read_err():
        for line in proc.stderr:
            err_lines.append(line)
            if "listening on udp" in line:
                listening.set()

    threading.Thread(target=read_err, daemon=True).start()
    try:
        assert listening.wait(HANG_S), "".join(err_lines)
        spec = next(ln for ln in err_lines if "listening on udp" in ln)
        host_port = spec.split("listening on udp ", 1)[1].split()[0]
        address = (host_port.rsplit(":", 1)[0], int(host_port.rsplit(":", 1)[1]))
        rss = {}

        def tick(k):
            if k in (len(lines) // 4, len(lines) - 1):
                rss[k] = _rss_mib(proc.pid)

        send_fuzz(address, lines, 10_000, seed, on_tick=tick)
        rc = proc.wait(timeout=HANG_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = "".join(err_lines)
    assert rc == 0, f"seed {seed}: exit {rc}\n{err[-3000:]}"
    assert "no usable record for 2 s" in err or "no datagram for 2 s" in err, err[-2000:]
    frames_out = [json.loads(s)["frame"] for s in out.read_text().splitlines()]
    _check_poses(frames_out, len(lines), seed, err)
    _check_counts(err, seed)
    a, b = rss[len(lines) // 4], rss[len(lines) - 1]
    summary = next((ln for ln in err_lines if " poses; " in ln), "")
    print(f"seed {seed}: {summary.strip()}; RSS {a:.1f} -> {b:.1f} MiB")  # shown with -s
    # 7,500 hostile datagrams and 2,700 frames go by between the samples; per-frame state that
    # grew by even 4 KB a frame would add 10 MiB; allocator and JAX noise is a few MiB
    assert b - a < 10.0, f"seed {seed}: RSS grew from {a:.1f} to {b:.1f} MiB"


def test_allow_remote_says_what_it_exposes(capsys):
    with pytest.raises(SystemExit):
        stream.main(["--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "any host that can reach the --udp port can inject tracker poses" in help_text
    rc = _in_thread(stream.main, ["--random-tiny", "--steps", str(STEPS), "--udp", "0.0.0.0:0",
                                  "--allow-remote", "--idle-timeout", "0.3"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "NOT loopback only; any host that can reach this port can inject" in err
    assert "no datagram for 0.3 s" in err


@pytest.mark.skipif(sources._SO_RXQ_OVFL is None, reason="SO_RXQ_OVFL is Linux's")
def test_kernel_drops_are_counted_as_input_lost(long_motion):
    lines = _lines(long_motion)
    idle = sources.IdleClock(0.5)
    src = sources.UdpSource("127.0.0.1:0", idle=idle)
    # a buffer of a few KiB (the kernel's minimum) holds a handful of 400-byte records
    src.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    counts = sources.InputCounts()
    parser = records.RecordParser(quat_order="xyzw", messages=records.Messages())
    batches = sources.device_frame_batches(iter(src), parser, vr.Resampler(), fmt="jsonl",
                                           idle=idle, pending=src.pending, counts=counts,
                                           kernel_dropped=lambda: src.kernel_dropped)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for ln in lines[:200]:  # all sent before the first read: most cannot be kept
            s.sendto(ln.encode(), src.address)
        first = next(batches)
        # the kernel tells its drop count on the datagrams queued after the drops
        for ln in lines[200:]:
            s.sendto(ln.encode(), src.address)
        frames = first + [f for b in _in_thread(list, batches) for f in b]
    # 200 sent at once into room for a handful (6 measured): well over 100 dropped
    assert counts.kernel_dropped is not None and counts.kernel_dropped > 100, counts
    # every record sent was received (a frame on the grid) or counted as dropped; the grid
    # also holds frames across the gap the drops left, so at least that many frames
    assert len(frames) >= len(lines) - counts.kernel_dropped - 1, (len(frames), counts)
    assert pipeline.StreamStats(input=counts).input_lost >= counts.kernel_dropped
