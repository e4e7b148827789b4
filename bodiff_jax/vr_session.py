"""Tracker records and recorded sessions: JSON lines and CSV of timestamped device poses.

Devices: ``head`` (alias ``hmd``), ``left`` (``left_hand``, ``lhand``), ``right``
(``right_hand``, ``rhand``). Positions in metres, quaternions per the convention (see
`bodiff_jax.vr`); times in seconds unless ``time_unit`` says otherwise ("ms", "us", "ns":
OpenXR's XrTime is nanoseconds).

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

Errors never stop a stream: a malformed line is reported with its line number and skipped; a
device with a NaN/inf value, a zero quaternion or a malformed pose is treated as missing (and
said so); out-of-order timestamps are dropped by the Resampler with a message. Messages go
through `Messages`, which caps repeats of one kind.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
from collections import Counter
from collections.abc import Callable, Iterable, Iterator

import numpy as np

from bodiff_jax import vr

DEVICE_ALIASES = {"head": 0, "hmd": 0, "left": 1, "left_hand": 1, "lhand": 1, "right": 2,
                  "right_hand": 2, "rhand": 2}
POS_KEYS = ("p", "pos", "position")
QUAT_KEYS = ("q", "quat", "rot", "rotation", "orientation")
TIME_KEYS = ("t", "time", "timestamp")
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
FORMATS = ("auto", "jsonl", "csv")


@dataclasses.dataclass
class Sample:
    """One device sample: time (seconds), device index (vr.DEVICES), position (3,) and unit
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
    return float(v)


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
        if quat_order not in vr.QUAT_ORDERS:
            raise ValueError(f"quat_order must be one of {vr.QUAT_ORDERS}, got {quat_order!r}")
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

    def parse_json(self, text: str | bytes, where: str) -> list[Sample]:
        """One JSON record (a line or a datagram) -> samples (empty if skipped)."""
        if isinstance(text, bytes):
            try:
                text = text.decode("utf-8")
            except UnicodeDecodeError:
                self.messages(f"{where}: not UTF-8 text: skipped", "malformed lines")
                return []
        text = text.strip()
        if not text or text.startswith("#"):
            return []
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as err:
            self.messages(f"{where}: malformed JSON ({err.msg} at column {err.colno}): skipped",
                          "malformed lines")
            return []
        return self.parse_record(obj, where)

    def parse_record(self, obj, where: str) -> list[Sample]:
        """A decoded JSON record (dict) -> samples."""
        if not isinstance(obj, dict):
            self.messages(f"{where}: expected a JSON object, got {type(obj).__name__}: skipped",
                          "malformed lines")
            return []
        t = self._time(obj, where)
        if t is None:
            return []
        if "device" in obj:
            name = obj["device"]
            d = DEVICE_ALIASES.get(str(name).lower()) if isinstance(name, str) else None
            if d is None:
                self.messages(f"{where}: unknown device {json.dumps(name)[:30]} (expected head, "
                              "left or right): skipped", "malformed lines")
                return []
            return [self._sample(t, d, obj, where)]
        found = {}
        for key, value in obj.items():
            d = DEVICE_ALIASES.get(key.lower()) if isinstance(key, str) else None
            if d is not None:
                found[d] = value
        if not found:
            self.messages(f"{where}: no device poses (expected keys head, left, right, or a "
                          "'device' field): skipped", "malformed lines")
            return []
        return [self._sample(t, d, found.get(d), where) for d in range(vr.NUM_DEVICES)]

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
        name = vr.DEVICES[d]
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
        norm = float(np.linalg.norm(q))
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
            return arr[:3], vr.reorder_quat(arr[3:], self.quat_order)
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
                q = vr.reorder_quat(_numbers(qv, 4, f"'{qk}'"), self.quat_order)
        elif all(k in v for k in ("qw", "qx", "qy", "qz")):
            q = np.array([_number(v[k], k) for k in ("qw", "qx", "qy", "qz")])
        else:
            raise _Bad("no orientation ('q' or qw, qx, qy, qz)")
        return p, q

    # -- CSV

    def parse_csv_line(self, text: str, where: str) -> list[Sample]:
        """One CSV line (the first non-comment line is the header) -> samples."""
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

    FIELDS = ("px", "py", "pz", "qw", "qx", "qy", "qz")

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
            for name in vr.DEVICES:
                idx = [col.get(f"{name}_{f}", col.get(f"{name}.{f}")) for f in self.FIELDS]
                if all(i is not None for i in idx):
                    self.groups[vr.DEVICES.index(name)] = idx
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
            parser.messages(f"{where}: {vr.DEVICES[d]}: a pose value is not a number: treated "
                            "as missing", "malformed poses")
            return Sample(t, d, None, None, where)
        return parser._sample(t, d, vals, where)


# ----------------------------------------------------------------------------- sources


def sniff_format(path: str | os.PathLike, first_line: str = "") -> str:
    """'csv' for *.csv or a first line not starting with '{', else 'jsonl'."""
    if os.fspath(path).lower().endswith(".csv"):
        return "csv"
    s = first_line.lstrip()
    return "jsonl" if (not s or s.startswith("{")) else "csv"


def iter_samples(
    lines: Iterable[str], parser: RecordParser, *, fmt: str = "jsonl", name: str = "line"
) -> Iterator[Sample]:
    """Samples of text lines (numbered from 1 in messages: '<name> 12')."""
    if fmt not in ("jsonl", "csv"):
        raise ValueError(f"format must be 'jsonl' or 'csv', got {fmt!r}")
    parse = parser.parse_json if fmt == "jsonl" else parser.parse_csv_line
    for n, line in enumerate(lines, start=1):
        yield from parse(line, f"{name} {n}")


def feed(resampler: vr.Resampler, samples: Iterable[Sample]) -> list[vr.DeviceFrame]:
    """Adds samples to a resampler; returns the frames that became due."""
    for s in samples:
        resampler.add(s.t, s.device, s.position, s.quat, where=s.where)
    return resampler.frames()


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
) -> list[vr.DeviceFrame]:
    """A recorded session (JSON lines or CSV, see the module docstring) resampled to `fps`.

    Gaps up to max_gap are interpolated (the whole file is known: lookahead = max_gap), longer
    ones held then flagged lost. Returns DeviceFrames (device poses in the file's convention,
    wxyz quaternions)."""
    path = os.fspath(path)
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    messages = Messages() if messages is None else messages
    parser = RecordParser(quat_order=quat_order, time_unit=time_unit, input_fps=input_fps,
                          messages=messages)
    rs = vr.Resampler(fps=fps, lookahead=max_gap, max_gap=max_gap,
                      on_message=lambda m: messages(f"{path}: {m}", "tracking changes"))
    frames: list[vr.DeviceFrame] = []
    with open(path, newline="") as f:
        text = f.read()
    lines = text.splitlines()
    first = next((ln for ln in lines if ln.strip() and not ln.lstrip().startswith("#")), "")
    kind = sniff_format(path, first) if fmt == "auto" else fmt
    parse = parser.parse_json if kind == "jsonl" else parser.parse_csv_line
    for n, line in enumerate(lines, start=1):
        frames.extend(feed(rs, parse(line, f"{path}:{n}")))
    frames.extend(rs.flush())
    if not frames:
        messages(f"{path}: no frames (no line with poses of all three devices)", "empty input")
    return frames


def frames_to_arrays(frames: list[vr.DeviceFrame]) -> dict[str, np.ndarray]:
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
        for d, name in enumerate(vr.DEVICES):
            p, q = positions[n, d], quats[n, d]
            if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
                rec[name] = None
            else:
                rec[name] = {"p": _round(p, digits),
                             "q": _round(vr.quat_to_order(q, quat_order), digits)}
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
        fields = list(_CsvLayout.FIELDS)
        if layout == "csv-long":
            w.writerow(["t", "device"] + fields)
        else:
            w.writerow(["t"] + [f"{d}_{f}" for d in vr.DEVICES for f in fields])
        for n in range(times.shape[0]):
            cells = []
            for d, name in enumerate(vr.DEVICES):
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
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(buf.getvalue())
    os.replace(tmp, path)
    return path


# ----------------------------------------------------------------------------- test motions


def _axis_angle_to_matrix_np(aa: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    k = aa / np.where(theta > 1e-12, theta, 1.0)
    K = np.zeros(aa.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    s, c = np.sin(theta)[..., None], np.cos(theta)[..., None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def synthetic_motion(seed: int = 0, seconds: float = 2.0) -> dict[str, np.ndarray]:
    """A synthetic motion (data.synthetic.generate_sequence, 60 fps) on the default skeleton:
    dict(times (T,), global_rotmats (T, 22, 3, 3), positions (T, 22, 3), pose_aa (T, 22, 3),
    trans (T, 3)) in the training frame (float64)."""
    from bodiff_jax.data.synthetic import SyntheticConfig, generate_sequence

    seconds = max(float(seconds), 0.5)
    seq = generate_sequence(int(seed), SyntheticConfig(min_seconds=seconds, max_seconds=seconds))
    n = seq["poses"].shape[0]
    aa = np.asarray(seq["poses"][:, :66], np.float64).reshape(n, 22, 3)
    rot, pos = vr.forward_kinematics_np(_axis_angle_to_matrix_np(aa), None, seq["trans"])
    return {"times": np.arange(n) / float(seq["mocap_framerate"]), "global_rotmats": rot,
            "positions": pos, "pose_aa": aa, "trans": np.asarray(seq["trans"], np.float64)}


def device_poses_from_motion(
    adapter: vr.DeviceAdapter, global_rotmats, positions
) -> tuple[np.ndarray, np.ndarray]:
    """Renders a full-body motion (T, 22, 3, 3) / (T, 22, 3) in the training frame to the
    device poses that would produce it: positions (T, 3, 3), quats (T, 3, 4) wxyz."""
    idx = list(vr.sk.TRACKED_JOINTS)
    return adapter.devices_from_joints(np.asarray(global_rotmats)[:, idx],
                                       np.asarray(positions)[:, idx])
