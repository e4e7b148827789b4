"""Recorded sessions: reading JSON-lines / CSV files of device poses onto the frame grid, and
writing them.

The record layouts are documented in `bodiff_jax.vr.records`; `read_session` parses a file
into samples and resamples them (`bodiff_jax.vr.resample`) to DeviceFrames; `write_session`
writes per-frame poses back in any of the layouts (atomically).
"""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Iterable

import numpy as np

from bodiff_jax.io import fileio
from bodiff_jax.vr.conventions import DEVICES
from bodiff_jax.vr.geometry import quat_to_order
from bodiff_jax.vr.records import (
    POSE_FIELDS,
    Messages,
    RecordParser,
    Rejected,
    Sample,
    numbered_lines,
)
from bodiff_jax.vr.resample import DeviceFrame, Resampler, TimestampGuard

FORMATS = ("auto", "jsonl", "csv")


def sniff_format(path: str | os.PathLike, first_line: str = "") -> str:
    """'csv' for *.csv or a first line not starting with '{', else 'jsonl'."""
    if os.fspath(path).lower().endswith(".csv"):
        return "csv"
    s = first_line.lstrip()
    return "jsonl" if (not s or s.startswith("{")) else "csv"


def feed(resampler: Resampler, samples: Iterable[Sample]) -> list[DeviceFrame]:
    """Adds samples to a resampler; returns the frames that became due."""
    for s in samples:
        resampler.add(s.t, s.device, s.position, s.quat, where=s.where)
    return resampler.frames()


def feed_guarded(guard: TimestampGuard, resampler: Resampler, samples: list[Sample],
                 where: str = "") -> tuple[list[DeviceFrame], bool]:
    """Adds the samples of one record (one time) through `guard` (a TimestampGuard: a wild
    time is held, then skipped or confirmed as a new timeline) -> (the frames that became due,
    whether the resampler took any sample: a record that moved the stream on)."""
    if not samples:
        return [], False
    key = samples[0].device if len(samples) == 1 else None  # a per-device record: its device
    admitted, restart = guard.admit(samples[0].t, samples, where, key)
    if restart:
        resampler.restart()
    took = False
    for group in admitted:
        for s in group:
            took |= resampler.add(s.t, s.device, s.position, s.quat, where=s.where)
    return (resampler.frames() if admitted else []), took


def read_session(
    path: str | os.PathLike,
    *,
    quat_order: str = "wxyz",
    time_unit: str = "s",
    input_fps: float = 60.0,
    fps: float = 60.0,
    max_gap: float = 0.5,
    fmt: str = "auto",
    messages: Messages | None = None,
) -> list[DeviceFrame]:
    """A recorded session (JSON lines or CSV, see `bodiff_jax.vr.records`) resampled to `fps`.

    Gaps up to max_gap are interpolated (the whole file is known: lookahead = max_gap), longer
    ones held then flagged lost. Returns DeviceFrames (device poses in the file's convention,
    wxyz quaternions)."""
    path = os.fspath(path)
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    messages = Messages() if messages is None else messages
    parser = RecordParser(quat_order=quat_order, time_unit=time_unit, input_fps=input_fps,
                          messages=messages)
    rs = Resampler(fps=fps, lookahead=max_gap, max_gap=max_gap,
                   on_message=lambda m: messages(f"{path}: {m}", "tracking changes"))
    guard = TimestampGuard(on_message=lambda m, kind: messages(f"{path}: {m}", kind))
    frames: list[DeviceFrame] = []
    kind = "csv" if fmt == "csv" or (fmt == "auto" and path.lower().endswith(".csv")) else (
        None if fmt == "auto" else fmt)
    with open(path, "rb") as f:  # line by line, each bounded; a bad line is one skip
        for line, where in numbered_lines(f, path):
            if isinstance(line, Rejected):
                parser.reject(line.reason, where)
                continue
            if kind is None:  # sniffed from the first line with content
                if not line.strip() or line.lstrip().startswith("#"):
                    continue
                kind = sniff_format(path, line)
            parse = parser.parse_json if kind == "jsonl" else parser.parse_csv_line
            frames.extend(feed_guarded(guard, rs, parse(line, where), where)[0])
    frames.extend(rs.flush())
    if not frames:
        messages(f"{path}: no frames (no line with poses of all three devices)", "empty input")
    return frames


def frames_to_arrays(frames: list[DeviceFrame]) -> dict[str, np.ndarray]:
    """DeviceFrames -> dict(index (K,), t (K,), positions (K, 3, 3), quats (K, 3, 4),
    status (K, 3))."""
    return {
        "index": np.array([f.index for f in frames], np.int64),
        "t": np.array([f.t for f in frames], np.float64),
        "positions": np.stack([f.positions for f in frames]) if frames else np.zeros((0, 3, 3)),
        "quats": np.stack([f.quats for f in frames]) if frames else np.zeros((0, 3, 4)),
        "status": np.stack([f.status for f in frames]) if frames else np.zeros((0, 3), np.int8),
    }


# ----------------------------------------------------------------------------- writers


def _round(v: np.ndarray, digits: int | None) -> list[float]:
    return [float(x) if digits is None else round(float(x), digits) for x in v]


def session_jsonl_lines(
    times, positions, quats, *, quat_order: str = "wxyz", digits: int | None = None
) -> list[str]:
    """Per-frame JSON records: times (N,), positions (N, 3, 3), quats (N, 3, 4) wxyz; a device
    with a NaN value is written as null. digits: round values (None: exact repr)."""
    out = []
    for n in range(len(times)):
        rec: dict = {"t": float(times[n])}
        for d, name in enumerate(DEVICES):
            p, q = positions[n, d], quats[n, d]
            if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
                rec[name] = None
            else:
                rec[name] = {"p": _round(p, digits),
                             "q": _round(quat_to_order(q, quat_order), digits)}
        out.append(json.dumps(rec))
    return out


def write_session(
    path: str | os.PathLike,
    times,
    positions,
    quats,
    *,
    quat_order: str = "wxyz",
    layout: str = "jsonl",
    digits: int | None = None,
) -> str:
    """Writes a session: layout "jsonl" (per-frame records), "csv-long" or "csv-wide"
    (quaternions as qw, qx, qy, qz columns); atomic. Returns the path."""
    path = os.fspath(path)
    times = np.asarray(times, np.float64)
    positions = np.asarray(positions, np.float64)
    quats = np.asarray(quats, np.float64)
    buf = io.StringIO()
    if layout == "jsonl":
        for line in session_jsonl_lines(times, positions, quats, quat_order=quat_order,
                                        digits=digits):
            buf.write(line + "\n")
    elif layout in ("csv-long", "csv-wide"):
        w = csv.writer(buf, lineterminator="\n")
        fields = list(POSE_FIELDS)
        if layout == "csv-long":
            w.writerow(["t", "device"] + fields)
        else:
            w.writerow(["t"] + [f"{d}_{f}" for d in DEVICES for f in fields])
        for n in range(times.shape[0]):
            cells = []
            for d, name in enumerate(DEVICES):
                vals = np.concatenate([positions[n, d], quats[n, d]])
                c = ["" if not np.isfinite(x) else repr(float(x)) for x in vals]
                if not all(np.isfinite(vals)):
                    c = [""] * 7
                if layout == "csv-long":
                    if c[0] != "":
                        w.writerow([repr(float(times[n])), name] + c)
                else:
                    cells += c
            if layout == "csv-wide":
                w.writerow([repr(float(times[n]))] + cells)
    else:
        raise ValueError(f"layout must be jsonl, csv-long or csv-wide, got {layout!r}")
    fileio.write_text(path, buf.getvalue())
    return path
