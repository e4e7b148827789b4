"""Reliability of stream input: every record is bounded (line / datagram size, JSON
nesting depth, number magnitude), every buffer is bounded, and bytes that are not UTF-8 skip
one record with a counted message on every source (stdin, a recording, UDP)."""

from __future__ import annotations

import io
import json
import socket
import sys
import tracemalloc

import numpy as np
import pytest
from test_stream import (
    STEPS,
    _adapter,
    _session_lines,
    motion,  # noqa: F401  (a fixture)
)

from bodiff_jax import vr
from bodiff_jax.commands import stream
from bodiff_jax.vr import records, resample, session, sources

DEEP = "[" * 200_000 + "]" * 200_000  # RecursionError in json.loads
HUGE_INT = '{"t": ' + "9" * 400 + ', "head": [0, 0, 0, 1, 0, 0, 0]}'  # OverflowError in float


def _parser():
    return records.RecordParser(messages=records.Messages())


@pytest.mark.parametrize("line", [DEEP, '{"head": ' + DEEP + "}", HUGE_INT,
                                  '{"t": 0, "head": [' + "9" * 400 + ', 0, 0, 1, 0, 0, 0]}',
                                  "x" * (records.MAX_RECORD_BYTES + 1),
                                  b"\xff\xfe{}"])
def test_one_bad_record_is_one_counted_skip(line):
    p = _parser()
    assert p.parse_json(line, "line 1") == []
    assert p.messages.counts["malformed lines"] == 1, p.messages.lines
    good = json.dumps({"t": 0.0, "head": [0, 0, 0, 1, 0, 0, 0], "left": None, "right": None})
    assert len(p.parse_json(good, "line 2")) == 3  # the stream goes on


def test_a_long_line_is_consumed_in_bounded_memory():
    good = '{"t": 0, "head": [0, 0, 0, 1, 0, 0, 0]}\n'
    data = (good + "y" * 8_000_000 + "\n" + good).encode()
    tracemalloc.start()
    got = list(records.numbered_lines(io.BytesIO(data), "stdin"))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert [w for _, w in got] == ["stdin:1", "stdin:2", "stdin:3"]
    assert isinstance(got[1][0], records.Rejected) and "longer than" in got[1][0].reason
    assert got[2][0] == good
    assert peak < 1_000_000, peak  # the data itself is 8 MB


def test_head_only_input_keeps_a_bounded_buffer():
    rs = resample.Resampler(fps=60.0)
    for k in range(20_000):  # the hands never report
        rs.add(k / 60.0, 0, np.zeros(3), np.array([1.0, 0, 0, 0]))
        assert rs.frames() == []
    assert sum(len(s) for s in rs._samples) <= 2


def test_a_flood_inside_the_lookahead_keeps_a_bounded_buffer():
    rs = resample.Resampler(fps=60.0, lookahead=0.5)
    for k in range(3 * resample.MAX_BUFFERED):
        rs.add(k * 1e-5, 0, np.zeros(3), np.array([1.0, 0, 0, 0]))
    assert len(rs._samples[0]) <= resample.MAX_BUFFERED


def test_a_recording_with_a_non_utf8_byte_is_replayed(tmp_path, motion):  # noqa: F811
    lines = [ln.encode() for ln in _session_lines(_adapter("openxr"), motion)]
    lines[3] = b'{"t": 0.05, "head": "\xff"}'
    path = tmp_path / "s.jsonl"
    path.write_bytes(b"\n".join(lines) + b"\n")
    msgs = records.Messages()
    frames = session.read_session(path, messages=msgs)
    assert msgs.counts["malformed lines"] == 1 and ":4: not UTF-8" in " ".join(msgs.lines)
    assert len(frames) == len(lines)


def test_udp_non_utf8_datagrams_are_counted_and_capped():
    src = sources.UdpSource("127.0.0.1:0", idle_timeout=0.5)
    msgs = records.Messages(limit=3)
    parser = records.RecordParser(messages=msgs)
    good = json.dumps({"t": 0.0, "head": [0, 0, 0, 1, 0, 0, 0], "left": [0, 0, 0, 1, 0, 0, 0],
                       "right": [0, 0, 0, 1, 0, 0, 0]}).encode()

    def send():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(20):
                s.sendto(b"\xff\xfe", src.address)
            s.sendto(good, src.address)

    send()  # queued in the bound socket before reading: no race with the idle timeout, which
    # then only ends the stream once the queue is drained
    rs = vr.Resampler(fps=60.0)
    frames = list(sources.device_frames(iter(src), parser, rs, fmt="jsonl"))
    assert msgs.counts["malformed lines"] == 20
    assert sum("not UTF-8" in m for m in msgs.lines) == 3  # the cap holds
    assert len(frames) == 1


def test_bodiff_stream_survives_hostile_stdin(motion, capsys, monkeypatch):  # noqa: F811
    lines = [ln.encode() for ln in _session_lines(_adapter("openxr"), motion)]
    hostile = [DEEP.encode(), HUGE_INT.encode(), b'{"t": 1, "head": "\xff"}',
               b"z" * 300_000]
    data = b"\n".join(lines[:5] + hostile + lines[5:]) + b"\n"
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(data), encoding="utf-8"))
    rc = stream.main(["--random-tiny", "--steps", str(STEPS), "--quiet"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "4 malformed lines" in cap.err
    assert len(cap.out.splitlines()) == len(lines) - 1  # every frame from 1 on
