"""Tracker records: JSON lines and CSV rows of timestamped device poses -> `Sample`s.

Devices: ``head`` (alias ``hmd``), ``left`` (``left_hand``, ``lhand``), ``right``
(``right_hand``, ``rhand``). Positions in metres, quaternions per the convention (see
`bodiff_jax.vr.conventions`); times in seconds unless ``time_unit`` says otherwise ("ms",
"us", "ns": OpenXR's XrTime is nanoseconds).

JSON lines (one JSON object per line, or per UDP datagram), either
* a per-frame record: ``{"t": 0.0167, "head": POSE, "left": POSE, "right": POSE}``, or
* a per-device record: ``{"t": 0.0167, "device": "left", ...POSE fields...}``,
where POSE is one of
* ``{"p": [x, y, z], "q": [4 numbers in the convention's quat order]}``
  (aliases: ``pos``/``position``; ``quat``/``rot``/``rotation``/``orientation``),
* ``{"p": [...], "q": {"w": .., "x": .., "y": .., "z": ..}}`` (order-free),
* ``{"px": .., "py": .., "pz": .., "qw": .., "qx": .., "qy": .., "qz": ..}`` (order-free),
* ``[x, y, z, q0, q1, q2, q3]`` (quaternion in the quat order),
* ``null`` or ``{"tracked": false}`` or a missing key: the device has no pose this frame.
Without a ``"t"`` field (in the first record) records are frames at ``input_fps``.

CSV (a header row is required; ``#`` lines are comments; column names are case-insensitive):
* long: ``t,device,px,py,pz,qw,qx,qy,qz`` (one row per device sample; columns in any order,
  extra columns ignored; ``time``/``timestamp`` for ``t``);
* wide: ``t,head_px,head_py,head_pz,head_qw,...,left_...,right_...`` (one row per frame;
  empty cells: that device has no pose).

Every record is bounded: a line or datagram longer than `MAX_RECORD_BYTES`, JSON nested deeper
than `MAX_JSON_DEPTH`, an integer of more than `MAX_INT_DIGITS` digits, or bytes that are not
UTF-8 make that one record a counted "malformed lines" skip (`Rejected` carries the reason from
a reader to the parser).

Errors never stop a stream: a malformed line is reported with its line number and skipped; a
device with a NaN/inf value, a position beyond `MAX_POSITION_M`, a zero or overflowing
quaternion or a malformed pose is treated as missing (and said so); out-of-order timestamps
are dropped by the Resampler, and implausible ones (`resample.plausible_time`, a jump from the
stream's clock) skipped by its `TimestampGuard`, with a message. Messages go
through `Messages`, which caps repeats of one kind.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from collections import Counter
from collections.abc import Callable, Iterator
from typing import BinaryIO, TextIO

import numpy as np

from bodiff_jax.vr.conventions import DEVICES, NUM_DEVICES
from bodiff_jax.vr.geometry import QUAT_ORDERS, reorder_quat

DEVICE_ALIASES = {"head": 0, "hmd": 0, "left": 1, "left_hand": 1, "lhand": 1, "right": 2,
                  "right_hand": 2, "rhand": 2}
POS_KEYS = ("p", "pos", "position")
QUAT_KEYS = ("q", "quat", "rot", "rotation", "orientation")
TIME_KEYS = ("t", "time", "timestamp")
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
# The per-device pose columns of a CSV row (long layout; prefixed "head_" etc. in the wide one).
POSE_FIELDS = ("px", "py", "pz", "qw", "qx", "qy", "qz")
# Bounds of one input record: a per-frame record is a few hundred bytes, nested 3 deep.
MAX_RECORD_BYTES = 65536
MAX_JSON_DEPTH = 8
MAX_INT_DIGITS = 20
# A device position further than this (metres) from the origin is not tracking: a room-scale
# space is tens of metres; 1e4 m leaves any offset room and keeps every product finite.
MAX_POSITION_M = 1e4


class Rejected(str):
    """A record a reader refused before parsing (too long, not UTF-8): an empty string that
    carries the reason; the parser reports it as a malformed line."""

    reason: str

    def __new__(cls, reason: str):
        obj = super().__new__(cls, "")
        obj.reason = reason
        return obj


def _json_depth_exceeds(text: str, limit: int) -> bool:
    """Whether brackets outside strings nest deeper than `limit` (cheap when few brackets)."""
    if text.count("{") + text.count("[") <= limit:
        return False
    depth, in_str, esc = 0, False, False
    for ch in text:
        if in_str:
            if esc:
                esc = False
            elif ch == "\\":
                esc = True
            elif ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
        elif ch in "{[":
            depth += 1
            if depth > limit:
                return True
        elif ch in "}]":
            depth -= 1
    return False


def _bounded_int(digits: str) -> int:
    if len(digits.lstrip("-")) > MAX_INT_DIGITS:
        raise _Bad(f"an integer of {len(digits.lstrip('-'))} digits (more than "
                   f"{MAX_INT_DIGITS})")
    return int(digits)


@dataclasses.dataclass
class Sample:
    """One device sample: time (seconds), device index (DEVICES), position (3,) and unit
    quaternion (4,) wxyz in the source convention, or both None (no valid pose); where: the
    source location ("line 12") for messages."""

    t: float
    device: int
    position: np.ndarray | None
    quat: np.ndarray | None
    where: str = ""


class Messages:
    """Collects and forwards messages; at most `limit` per kind are forwarded (then one notice),
    all are counted. sink: a callable taking a str (e.g. a stderr printer), or None."""

    def __init__(self, sink: Callable[[str], None] | None = None, *, limit: int = 10):
        self.sink, self.limit = sink, limit
        self.counts: Counter = Counter()
        self.lines: list[str] = []

    def __call__(self, msg: str, kind: str = "info") -> None:
        self.counts[kind] += 1
        n = self.counts[kind]
        if n <= self.limit:
            self._emit(msg)
        elif n == self.limit + 1:
            self._emit(f"(further '{kind}' messages not shown; counted in the summary)")

    def _emit(self, msg: str) -> None:
        self.lines.append(msg)
        if self.sink is not None:
            self.sink(msg)

    def summary(self) -> str:
        kinds = {k: v for k, v in self.counts.items() if k != "info"}
        if not kinds:
            return "no input problems"
        return ", ".join(f"{v} {k}" for k, v in sorted(kinds.items()))


class _Bad(ValueError):
    pass


def _number(v, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _Bad(f"{what} must be a number, got {json.dumps(v)[:40]}")
    try:
        return float(v)
    except OverflowError:
        raise _Bad(f"{what} is too large") from None


def _numbers(v, n: int, what: str) -> np.ndarray:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise _Bad(f"{what} must be a list of {n} numbers, got {json.dumps(v)[:60]}")
    return np.array([_number(x, what) for x in v], np.float64)


class RecordParser:
    """Parses JSON records / CSV rows into Samples.

    quat_order: the order of quaternion lists ("wxyz" | "xyzw"); time_unit: "s" | "ms" | "us" |
    "ns"; input_fps: the frame rate of records without timestamps; messages: a Messages.
    """

    def __init__(
        self,
        *,
        quat_order: str = "wxyz",
        time_unit: str = "s",
        input_fps: float = 60.0,
        messages: Messages | None = None,
    ):
        if quat_order not in QUAT_ORDERS:
            raise ValueError(f"quat_order must be one of {QUAT_ORDERS}, got {quat_order!r}")
        if time_unit not in TIME_UNITS:
            raise ValueError(f"time_unit must be one of {tuple(TIME_UNITS)}, got {time_unit!r}")
        if not (np.isfinite(input_fps) and input_fps > 0):
            raise ValueError(f"input_fps must be positive, got {input_fps}")
        self.quat_order, self.unit, self.input_fps = quat_order, TIME_UNITS[time_unit], input_fps
        self.messages = Messages() if messages is None else messages
        self._timed: bool | None = None  # decided by the first record
        self._count = 0
        self._csv: _CsvLayout | None = None

    # -- JSON

    def reject(self, reason: str, where: str) -> list[Sample]:
        """Reports a record refused unparsed (too long, not UTF-8, ...) -> no samples."""
        self.messages(f"{where}: {reason}: skipped", "malformed lines")
        return []

    def _text(self, text: str | bytes, where: str) -> str | None:
        """The record as bounded text, or None when it was refused (and reported)."""
        if isinstance(text, Rejected):
            self.reject(text.reason, where)
            return None
        if len(text) > MAX_RECORD_BYTES:
            self.reject(f"record longer than {MAX_RECORD_BYTES} bytes", where)
            return None
        if isinstance(text, bytes):
            try:
                text = text.decode("utf-8")
            except UnicodeDecodeError:
                self.reject("not UTF-8 text", where)
                return None
        return text

    def parse_json(self, text: str | bytes, where: str) -> list[Sample]:
        """One JSON record (a line or a datagram) -> samples (empty if skipped)."""
        text = self._text(text, where)
        if text is None:
            return []
        text = text.strip()
        if not text or text.startswith("#"):
            return []
        if _json_depth_exceeds(text, MAX_JSON_DEPTH):
            return self.reject(f"JSON nested deeper than {MAX_JSON_DEPTH} levels", where)
        try:
            obj = json.loads(text, parse_int=_bounded_int)
        except json.JSONDecodeError as err:
            self.messages(f"{where}: malformed JSON ({err.msg} at column {err.colno}): skipped",
                          "malformed lines")
            return []
        except _Bad as err:
            return self.reject(str(err), where)
        except (RecursionError, ValueError, OverflowError) as err:  # belt and braces
            return self.reject(f"unparsable JSON ({type(err).__name__})", where)
        return self.parse_record(obj, where)

    def parse_record(self, obj, where: str) -> list[Sample]:
        """A decoded JSON record (dict) -> samples."""
        if not isinstance(obj, dict):
            self.messages(f"{where}: expected a JSON object, got {type(obj).__name__}: skipped",
                          "malformed lines")
            return []
        # the devices first: a record without any is skipped before its time is looked at
        # (so a stray first record cannot decide whether the records carry times)
        if "device" in obj:
            name = obj["device"]
            d = DEVICE_ALIASES.get(str(name).lower()) if isinstance(name, str) else None
            if d is None:
                self.messages(f"{where}: unknown device {json.dumps(name)[:30]} (expected head, "
                              "left or right): skipped", "malformed lines")
                return []
            t = self._time(obj, where)
            return [] if t is None else [self._sample(t, d, obj, where)]
        found = {}
        for key, value in obj.items():
            d = DEVICE_ALIASES.get(key.lower()) if isinstance(key, str) else None
            if d is not None:
                found[d] = value
        if not found:
            self.messages(f"{where}: no device poses (expected keys head, left, right, or a "
                          "'device' field): skipped", "malformed lines")
            return []
        t = self._time(obj, where)
        if t is None:
            return []
        return [self._sample(t, d, found.get(d), where) for d in range(NUM_DEVICES)]

    def _time(self, obj: dict, where: str) -> float | None:
        key = next((k for k in TIME_KEYS if k in obj), None)
        if self._timed is None:
            self._timed = key is not None
            if not self._timed:
                self.messages(f"{where}: records have no 't' field: taking them as frames at "
                              f"{self.input_fps:g} fps")
        if not self._timed:
            t = self._count / self.input_fps
            self._count += 1
            return t
        if key is None:
            self.messages(f"{where}: no 't' field (earlier records had one): skipped",
                          "malformed lines")
            return None
        try:
            t = _number(obj[key], f"'{key}'") * self.unit
        except _Bad as err:
            self.messages(f"{where}: {err}: skipped", "malformed lines")
            return None
        if not math.isfinite(t):
            self.messages(f"{where}: timestamp is not finite: skipped", "malformed lines")
            return None
        return t

    def _sample(self, t: float, d: int, value, where: str) -> Sample:
        name = DEVICES[d]
        try:
            pose = self._pose(value)
        except _Bad as err:
            self.messages(f"{where}: {name}: {err}: treated as missing", "malformed poses")
            return Sample(t, d, None, None, where)
        if pose is None:
            return Sample(t, d, None, None, where)
        p, q = pose
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            self.messages(f"{where}: {name} has a NaN or infinite value: treated as missing",
                          "NaN poses")
            return Sample(t, d, None, None, where)
        if float(np.max(np.abs(p))) > MAX_POSITION_M:
            self.messages(f"{where}: {name} position is more than {MAX_POSITION_M:g} m from the "
                          "origin: treated as missing", "malformed poses")
            return Sample(t, d, None, None, where)
        with np.errstate(over="ignore"):  # an overflowing norm is refused just below
            norm = float(np.linalg.norm(q))
        if not math.isfinite(norm):
            self.messages(f"{where}: {name} quaternion is too large to normalize: treated as "
                          "missing", "malformed poses")
            return Sample(t, d, None, None, where)
        if norm < 1e-6:
            self.messages(f"{where}: {name} quaternion has zero length: treated as missing",
                          "malformed poses")
            return Sample(t, d, None, None, where)
        if abs(norm - 1.0) > 0.05:
            self.messages(f"{where}: {name} quaternion has length {norm:.3f}: normalized",
                          "non-unit quaternions")
        return Sample(t, d, p, q / norm, where)

    def _pose(self, v) -> tuple[np.ndarray, np.ndarray] | None:
        if v is None:
            return None
        if isinstance(v, (list, tuple)):
            arr = _numbers(v, 7, "a pose list [x, y, z, q0, q1, q2, q3]")
            return arr[:3], reorder_quat(arr[3:], self.quat_order)
        if not isinstance(v, dict):
            raise _Bad(f"a pose must be an object, a list of 7 numbers or null, got "
                       f"{type(v).__name__}")
        if v.get("tracked", True) is False:
            return None
        pk = next((k for k in POS_KEYS if k in v), None)
        if pk is not None:
            p = _numbers(v[pk], 3, f"'{pk}'")
        elif all(k in v for k in ("px", "py", "pz")):
            p = np.array([_number(v[k], k) for k in ("px", "py", "pz")])
        else:
            raise _Bad("no position ('p' or px, py, pz)")
        qk = next((k for k in QUAT_KEYS if k in v), None)
        if qk is not None:
            qv = v[qk]
            if isinstance(qv, dict):
                if not all(c in qv for c in "wxyz"):
                    raise _Bad(f"'{qk}' as an object needs w, x, y, z")
                q = np.array([_number(qv[c], f"{qk}.{c}") for c in "wxyz"])
            else:
                q = reorder_quat(_numbers(qv, 4, f"'{qk}'"), self.quat_order)
        elif all(k in v for k in ("qw", "qx", "qy", "qz")):
            q = np.array([_number(v[k], k) for k in ("qw", "qx", "qy", "qz")])
        else:
            raise _Bad("no orientation ('q' or qw, qx, qy, qz)")
        return p, q

    # -- CSV

    def parse_csv_line(self, text: str, where: str) -> list[Sample]:
        """One CSV line (the first non-comment line is the header) -> samples."""
        text = self._text(text, where)
        if text is None:
            return []
        stripped = text.strip()
        if not stripped or stripped.startswith("#"):
            return []
        try:
            row = next(csv.reader([stripped]))
        except csv.Error as err:
            self.messages(f"{where}: malformed CSV ({err}): skipped", "malformed lines")
            return []
        if self._csv is None:
            self._csv = _CsvLayout([c.strip().lower() for c in row], where)
            return []
        return self._csv.samples(self, row, where)


class _CsvLayout:
    """Column indices of a CSV header (long or wide layout)."""

    FIELDS = POSE_FIELDS

    def __init__(self, header: list[str], where: str):
        self.n = len(header)
        col = {name: i for i, name in enumerate(header)}
        self.t = next((col[k] for k in TIME_KEYS if k in col), None)
        if self.t is None:
            raise ValueError(f"{where}: CSV header has no t/time/timestamp column: {header}")
        if "device" in col:
            missing = [f for f in self.FIELDS if f not in col]
            if missing:
                raise ValueError(f"{where}: CSV header (long layout) lacks {missing}")
            self.long = True
            self.device = col["device"]
            self.cols = [col[f] for f in self.FIELDS]
        else:
            self.long = False
            self.groups: dict[int, list[int]] = {}
            for name in DEVICES:
                idx = [col.get(f"{name}_{f}", col.get(f"{name}.{f}")) for f in self.FIELDS]
                if all(i is not None for i in idx):
                    self.groups[DEVICES.index(name)] = idx
                elif any(i is not None for i in idx):
                    raise ValueError(f"{where}: CSV header has some but not all of the "
                                     f"{name}_px..{name}_qz columns")
            if not self.groups:
                raise ValueError(f"{where}: CSV header has neither a 'device' column (long "
                                 "layout) nor head_px.. columns (wide layout)")

    def samples(self, parser: RecordParser, row: list[str], where: str) -> list[Sample]:
        msg = parser.messages
        if len(row) != self.n:
            msg(f"{where}: {len(row)} fields, the header has {self.n}: skipped", "malformed lines")
            return []
        try:
            t = float(row[self.t]) * parser.unit
        except ValueError:
            msg(f"{where}: time {row[self.t]!r} is not a number: skipped", "malformed lines")
            return []
        if not math.isfinite(t):
            msg(f"{where}: timestamp is not finite: skipped", "malformed lines")
            return []
        if self.long:
            d = DEVICE_ALIASES.get(row[self.device].strip().lower())
            if d is None:
                msg(f"{where}: unknown device {row[self.device]!r}: skipped", "malformed lines")
                return []
            return [self._one(parser, t, d, [row[i] for i in self.cols], where)]
        return [self._one(parser, t, d, [row[i] for i in idx], where)
                for d, idx in sorted(self.groups.items())]

    def _one(self, parser: RecordParser, t: float, d: int, cells: list[str], where: str) -> Sample:
        cells = [c.strip() for c in cells]
        if all(c == "" for c in cells):
            return Sample(t, d, None, None, where)
        try:
            vals = {f: float(c) for f, c in zip(self.FIELDS, cells)}
        except ValueError:
            parser.messages(f"{where}: {DEVICES[d]}: a pose value is not a number: treated "
                            "as missing", "malformed poses")
            return Sample(t, d, None, None, where)
        return parser._sample(t, d, vals, where)


def numbered_lines(stream: TextIO | BinaryIO, name: str, *,
                   max_bytes: int = MAX_RECORD_BYTES) -> Iterator[tuple[str, str]]:
    """Lines of a stream as (text, "<name>:<n>"), read one at a time (live stdin).

    Read as bytes (a text stream's underlying buffer), at most `max_bytes` per line held in
    memory: a longer line is consumed to its end and yielded as a `Rejected` record, as is a
    line that is not UTF-8, so one bad line never stops the stream or grows memory."""
    raw = stream if isinstance(stream, (io.RawIOBase, io.BufferedIOBase)) else getattr(
        stream, "buffer", None)
    n = 0
    while True:
        if raw is None:  # a text stream without bytes underneath (io.StringIO)
            line = stream.readline(max_bytes + 1)
        else:
            line = raw.readline(max_bytes + 1)
        if not line:
            return
        n += 1
        where = f"{name}:{n}"
        newline = "\n" if isinstance(line, str) else b"\n"
        if len(line) > max_bytes and not line.endswith(newline):
            while line and not line.endswith(newline):  # drop the rest of the line
                line = (stream if raw is None else raw).readline(max_bytes + 1)
            yield Rejected(f"line longer than {max_bytes} bytes"), where
            continue
        if isinstance(line, bytes):
            try:
                line = line.decode("utf-8")
            except UnicodeDecodeError:
                yield Rejected("not UTF-8 text"), where
                continue
        yield line, where
