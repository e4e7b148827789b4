"""`bodiff stream`: online full-body poses from VR tracker frames (HMD + two controllers).

    bodiff stream --random-tiny --synthetic 0                      # demo: no headset, no weights
    bodiff stream --checkpoint runs/tiny < frames.jsonl            # JSON lines on stdin
    bodiff stream --checkpoint runs/tiny --udp 127.0.0.1:9000      # one JSON per datagram
    bodiff stream --checkpoint runs/tiny --input session.csv --realtime --gif session.gif
    bodiff stream --checkpoint runs/tiny --convention unity --calibrate 1.0 --out poses.jsonl

Input: tracker records (bodiff_jax.vr_session documents the JSON and CSV layouts) in the
device convention `--convention` (openxr | unity | generic --up +z --forward +x | smpl, see
bodiff_jax.vr), resampled to `--fps` (60, the training rate). Records are taken from stdin
(default), a UDP socket (loopback only unless --allow-remote), a recorded file (`--input`, as
fast as possible or `--realtime`), or a synthetic motion rendered into the convention
(`--synthetic SEED`). Dropped devices are interpolated / held for up to --max-gap seconds, then
flagged lost; malformed lines, NaN poses and out-of-order timestamps are reported on stderr
and skipped, and the stream goes on.

Per frame: device poses -> tracked joints in the training frame (DeviceAdapter, calibrated)
-> the 54-D sparse frame (TrackerSignal) -> inference.Streamer.push -> local 6D rotations ->
forward kinematics on the default skeleton, translated so that the head joint sits on the
tracked head. The first frame has no predecessor (no rotation velocity) and gets no pose.

Output, one record a frame, to stdout or --out:
* ``--format jsonl`` (default): ``{"frame": k, "t": seconds, "status": {"head": "ok",
  "left": "held", "right": "ok"}, "rot6d": 22 x 6 (or "rot_aa": 22 x 3 with --rotations aa),
  "positions": 22 x 3, "compute_ms": model time}``. Rotations are local (root = global
  orientation in the training frame), 6D = the first two columns of R. Positions are metres in
  the training frame at the default skeleton's size (--positions-frame training, default) or
  mapped back into the input convention's world at the user's size (device).
* ``--format npy-stream``: 8 bytes magic ``BDSTRM01``, a uint32 little-endian header length
  H, H bytes of UTF-8 JSON (fields and shapes, status names, joint names, t0, fps, frames),
  then one record per frame of ``record_floats`` little-endian float32 values: frame index,
  t - t0 (seconds), status (3 codes: 0 ok, 1 interpolated, 2 held, 3 lost), compute_ms,
  rotations (22 x 6 or 22 x 3), positions (22 x 3). `read_npy_stream` reads it back.

stderr: messages, a running latency line every --latency-every frames (model compute ms per
frame and the whole pipeline's, mean and p95 over the last frames) and a summary at the end.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import ipaddress
import json
import math
import os
import socket
import struct
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any, BinaryIO, TextIO

import numpy as np

from bodiff_jax import vr
from bodiff_jax import vr_session as vs

NPY_STREAM_MAGIC = b"BDSTRM01"
ROTATIONS = ("6d", "aa")
POSITION_FRAMES = ("training", "device")


def _log(msg: str) -> None:
    print(f"bodiff stream: {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- the core


@dataclasses.dataclass
class PoseRecord:
    """One output frame: frame index, time t (s), status (3,) int8 per device (vr.STATUS_NAMES),
    sparse (54,) the model input, local6d (22, 6), positions (22, 3) (training frame, head on
    the tracked head), compute_ms (Streamer.push until the pose is on the host), pipeline_ms
    (device poses to pose record)."""

    frame: int
    t: float
    status: np.ndarray
    sparse: np.ndarray
    local6d: np.ndarray
    positions: np.ndarray
    compute_ms: float
    pipeline_ms: float


def pose_positions(local6d: np.ndarray, head_position: np.ndarray) -> np.ndarray:
    """Local 6D (22, 6) -> joint positions (22, 3) of the default skeleton (Gram-Schmidt
    decoding), translated so that the head joint sits at head_position (3,)."""
    _, pos = vr.forward_kinematics_np(vr.sixd_to_matrix_gs(local6d))
    return pos + (np.asarray(head_position) - pos[vr.sk.HEAD])


class StreamPipeline:
    """DeviceFrames -> PoseRecords: adapter -> TrackerSignal -> Streamer -> FK.

    push(frame) -> list of records (empty for the first frame, while calibrating, or when the
    frame starts a restarted grid). calibrate_seconds > 0: the first frames (that long) are
    used to estimate a calibration (vr.calibrate, `calibration_pose`, `scale_from`; retried on
    the next frames while the user moves), then streamed with it. on_message: a callable(str).
    """

    def __init__(
        self,
        streamer,
        adapter: vr.DeviceAdapter,
        *,
        calibrate_seconds: float = 0.0,
        calibration_pose: str = "T",
        scale_from: str = "head",
        on_message: Callable[[str], None] | None = None,
        on_calibrated: Callable[[vr.Calibration, dict], None] | None = None,
    ):
        self.streamer = streamer
        self.adapter = adapter
        self.signal = vr.TrackerSignal(first_frame="skip")
        self.calibrate_seconds = float(calibrate_seconds)
        self.calibration_pose, self.scale_from = calibration_pose, scale_from
        self._msg = on_message or (lambda m: None)
        self._on_calibrated = on_calibrated
        self._calib_buffer: list[vr.DeviceFrame] = []
        self.calibration_report: dict | None = None
        self.calibrating = self.calibrate_seconds > 0

    def push(self, frame: vr.DeviceFrame) -> list[PoseRecord]:
        if self.calibrating:
            return self._calibration_step(frame)
        rec = self._process(frame)
        return [] if rec is None else [rec]

    def finish(self) -> list[PoseRecord]:
        if self.calibrating:
            self._msg(f"input ended while calibrating ({len(self._calib_buffer)} frames): no "
                      "calibration, nothing streamed")
        return []

    def _calibration_step(self, frame: vr.DeviceFrame) -> list[PoseRecord]:
        buf = self._calib_buffer
        if frame.restart:
            buf.clear()
        if not buf or frame.t - buf[0].t + 1e-9 < self.calibrate_seconds:
            buf.append(frame)  # the calibration window: frames within the first seconds
            return []
        good = [f for f in buf if np.all(f.status == vr.OK)]
        try:
            if len(good) < max(2, len(buf) // 2):
                raise vr.CalibrationError("devices were not tracked during calibration")
            cal, report = vr.calibrate(
                self.adapter,
                np.stack([f.positions for f in good]),
                np.stack([f.quats for f in good]),
                pose=self.calibration_pose,
                scale_from=self.scale_from,
            )
        except vr.CalibrationError as err:
            self._msg(f"calibration at t={frame.t:.2f} s failed: {err}; trying again")
            del buf[: max(1, len(buf) // 2)]
            buf.append(frame)
            return []
        self.adapter = self.adapter.with_calibration(cal)
        self.calibration_report = report
        self.calibrating = False
        self._msg(
            f"calibrated from {report['frames']} frames ({report['pose']}-pose): scale "
            f"{report['scale']:.3f} (user about {report['user_height_m']:.2f} m), yaw "
            f"{report['yaw_deg']:.1f} deg, floor {report['floor']:.3f}, residuals "
            + ", ".join(f"{k} {v * 100:.1f} cm" for k, v in report["residual_m"].items()))
        if self._on_calibrated is not None:
            self._on_calibrated(cal, report)
        frames, self._calib_buffer = buf + [frame], []
        out = []
        for f in frames:
            rec = self._process(f)
            if rec is not None:
                out.append(rec)
        return out

    def _process(self, frame: vr.DeviceFrame) -> PoseRecord | None:
        t_start = time.perf_counter()
        if frame.restart:
            self.signal.reset()
            self.streamer.reset()
        rot, pos = self.adapter.joints_from_devices(frame.positions, frame.quats)
        sparse = self.signal.push(rot, pos)
        if sparse is None:
            return None
        t_model = time.perf_counter()
        local6d = np.asarray(self.streamer.push(sparse.astype(np.float32)), np.float64)
        compute_ms = (time.perf_counter() - t_model) * 1e3
        positions = pose_positions(local6d, pos[0])
        return PoseRecord(frame.index, frame.t, frame.status.copy(), sparse, local6d, positions,
                          compute_ms, (time.perf_counter() - t_start) * 1e3)


def run_frames(pipeline: StreamPipeline, frames: Iterable[vr.DeviceFrame]) -> list[PoseRecord]:
    """All records of an iterable of frames (then pipeline.finish())."""
    out: list[PoseRecord] = []
    for f in frames:
        out.extend(pipeline.push(f))
    out.extend(pipeline.finish())
    return out


# ----------------------------------------------------------------------------- latency


class LatencyMeter:
    """Running per-frame timings (ms): mean and p95 over the last `window` frames and overall."""

    def __init__(self, window: int = 600):
        self.recent: dict[str, collections.deque] = {}
        self.all: dict[str, list[float]] = {}
        self.window = window

    def add(self, **ms: float) -> None:
        for k, v in ms.items():
            self.recent.setdefault(k, collections.deque(maxlen=self.window)).append(v)
            self.all.setdefault(k, []).append(v)

    @staticmethod
    def stats(values) -> tuple[float, float]:
        a = np.asarray(values, np.float64)
        return (float(a.mean()), float(np.percentile(a, 95))) if a.size else (math.nan, math.nan)

    def line(self, frame: int) -> str:
        parts = []
        for k, dq in self.recent.items():
            mean, p95 = self.stats(dq)
            parts.append(f"{k} {dq[-1]:.1f} ms (mean {mean:.1f}, p95 {p95:.1f})")
        return f"frame {frame}: " + " | ".join(parts) + f" over the last {len(dq)} frames"

    def summary(self) -> dict[str, dict[str, float]]:
        return {k: dict(zip(("mean_ms", "p95_ms"), self.stats(v)), frames=len(v))
                for k, v in self.all.items()}


# ----------------------------------------------------------------------------- writers


class _Converter:
    """Record -> output arrays (rotations as 6D or axis-angle, positions in a frame)."""

    def __init__(self, rotations: str, positions_frame: str, adapter_fn: Callable[[], Any]):
        if rotations not in ROTATIONS:
            raise ValueError(f"rotations must be one of {ROTATIONS}, got {rotations!r}")
        if positions_frame not in POSITION_FRAMES:
            raise ValueError(f"positions frame must be one of {POSITION_FRAMES}")
        self.rotations, self.positions_frame, self._adapter = rotations, positions_frame, adapter_fn

    def rot(self, rec: PoseRecord) -> np.ndarray:
        if self.rotations == "6d":
            return rec.local6d
        return vr.matrix_to_axis_angle_np(vr.sixd_to_matrix_gs(rec.local6d))

    def positions(self, rec: PoseRecord) -> np.ndarray:
        if self.positions_frame == "training":
            return rec.positions
        return self._adapter().positions_to_device(rec.positions)


class JsonlWriter:
    """One JSON object per line (flushed per record)."""

    def __init__(self, stream: TextIO, conv: _Converter, *, digits: int = 6):
        self.stream, self.conv, self.digits = stream, conv, digits

    def write(self, rec: PoseRecord) -> None:
        d = self.digits
        key = "rot6d" if self.conv.rotations == "6d" else "rot_aa"
        out = {
            "frame": int(rec.frame),
            "t": round(float(rec.t), 6),
            "status": {n: vr.STATUS_NAMES[int(s)] for n, s in zip(vr.DEVICES, rec.status)},
            key: np.round(self.conv.rot(rec), d).tolist(),
            "positions": np.round(self.conv.positions(rec), d).tolist(),
            "compute_ms": round(float(rec.compute_ms), 3),
        }
        self.stream.write(json.dumps(out, separators=(",", ":")) + "\n")
        self.stream.flush()

    def close(self) -> None:
        self.stream.flush()


class NpyStreamWriter:
    """The npy-stream binary format (module docstring); the header is written with the first
    record (it holds t0)."""

    def __init__(self, stream: BinaryIO, conv: _Converter, *, meta: dict):
        self.stream, self.conv, self.meta = stream, conv, meta
        self.rot_shape = [22, 6] if conv.rotations == "6d" else [22, 3]
        self.fields = [("frame", []), ("t", []), ("status", [3]), ("compute_ms", []),
                       ("rot6d" if conv.rotations == "6d" else "rot_aa", self.rot_shape),
                       ("positions", [22, 3])]
        self.record_floats = sum(int(np.prod(s)) if s else 1 for _, s in self.fields)
        self.t0: float | None = None

    def _header(self, t0: float) -> bytes:
        head = {
            "format": "bodiff-npy-stream", "version": 1, "dtype": "<f4",
            "record_floats": self.record_floats,
            "fields": [{"name": n, "shape": s} for n, s in self.fields],
            "status_names": list(vr.STATUS_NAMES), "devices": list(vr.DEVICES),
            "joint_names": list(vr.sk.JOINT_NAMES), "t0": t0,
            "rotations": "local (root: global orientation, training frame); 6D = first two "
                         "columns of R; aa = axis-angle radians",
            **self.meta,
        }
        body = json.dumps(head).encode()
        body += b" " * ((-(len(NPY_STREAM_MAGIC) + 4 + len(body))) % 16)
        return NPY_STREAM_MAGIC + struct.pack("<I", len(body)) + body

    def write(self, rec: PoseRecord) -> None:
        if self.t0 is None:
            self.t0 = float(rec.t)
            self.stream.write(self._header(self.t0))
        vals = np.concatenate([
            [rec.frame, rec.t - self.t0], rec.status.astype(np.float64), [rec.compute_ms],
            self.conv.rot(rec).reshape(-1), self.conv.positions(rec).reshape(-1)])
        self.stream.write(vals.astype("<f4").tobytes())
        self.stream.flush()

    def close(self) -> None:
        self.stream.flush()


def read_npy_stream(source: str | os.PathLike | bytes) -> tuple[dict, dict[str, np.ndarray]]:
    """Reads an npy-stream file (or its bytes) -> (header, dict of arrays (K, ...) by field).
    A truncated last record is ignored."""
    if isinstance(source, bytes):
        data = source
    else:
        with open(os.fspath(source), "rb") as f:
            data = f.read()
    if data[:8] != NPY_STREAM_MAGIC:
        raise ValueError("not an npy-stream (bad magic)")
    (hlen,) = struct.unpack("<I", data[8:12])
    header = json.loads(data[12 : 12 + hlen].decode())
    n = header["record_floats"]
    body = np.frombuffer(data[12 + hlen :], "<f4")
    body = body[: body.size // n * n].reshape(-1, n)
    out, col = {}, 0
    for f in header["fields"]:
        size = int(np.prod(f["shape"])) if f["shape"] else 1
        arr = body[:, col : col + size]
        out[f["name"]] = arr.reshape((-1, *f["shape"])) if f["shape"] else arr[:, 0]
        col += size
    return header, out


# ----------------------------------------------------------------------------- sources


def parse_host_port(spec: str, *, allow_remote: bool = False) -> tuple[str, int]:
    """'HOST:PORT' -> (host, port); refuses non-loopback hosts unless allow_remote."""
    host, sep, port_s = spec.rpartition(":")
    if not sep or not host:
        raise ValueError(f"--udp expects HOST:PORT (e.g. 127.0.0.1:9000), got {spec!r}")
    host = host.strip("[]")
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"--udp port must be a number, got {port_s!r}") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"--udp port must be in 0..65535, got {port}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except socket.gaierror as err:
        raise ValueError(f"--udp host {host!r} cannot be resolved ({err})") from None
    if not allow_remote:
        for info in infos:
            addr = ipaddress.ip_address(info[4][0].split("%")[0])
            if not addr.is_loopback:
                raise ValueError(
                    f"--udp {spec}: {addr} is not a loopback address; listening on it exposes "
                    "the stream to the network: pass --allow-remote to do so")
    return host, port


class UdpSource:
    """JSON records from UDP datagrams (one record per datagram; several lines allowed).
    Binds on construction (`address` is the bound (host, port)); iteration ends after
    `idle_timeout` seconds without a datagram (None: never)."""

    def __init__(self, spec: str, *, allow_remote: bool = False, idle_timeout: float | None = None,
                 on_message: Callable[[str], None] | None = None):
        host, port = parse_host_port(spec, allow_remote=allow_remote)
        info = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
        self.sock = socket.socket(info[0], socket.SOCK_DGRAM)
        self.sock.bind(info[4])
        self.address = self.sock.getsockname()[:2]
        self.sock.settimeout(idle_timeout)
        self.idle_timeout = idle_timeout
        self._msg = on_message or (lambda m: None)

    def __iter__(self) -> Iterator[tuple[str, str]]:
        n = 0
        try:
            while True:
                try:
                    data, _addr = self.sock.recvfrom(65536)
                except TimeoutError:
                    self._msg(f"no datagram for {self.idle_timeout:g} s: stopping")
                    return
                n += 1
                try:
                    text = data.decode("utf-8")
                except UnicodeDecodeError:
                    self._msg(f"datagram {n}: not UTF-8 text: skipped")
                    continue
                for i, line in enumerate(text.splitlines() or [""]):
                    yield line, f"datagram {n}" + (f" line {i + 1}" if i else "")
        finally:
            self.sock.close()

    def close(self) -> None:
        self.sock.close()


def _lines_of(stream: TextIO, name: str) -> Iterator[tuple[str, str]]:
    n = 0
    while True:
        line = stream.readline()
        if not line:
            return
        n += 1
        yield line, f"{name}:{n}"


# ----------------------------------------------------------------------------- CLI


def _floats3(text: str) -> tuple[float, float, float]:
    parts = [p for p in text.replace(",", " ").split() if p]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x,y,z numbers, got {text!r}") from None
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"expected 3 numbers x,y,z, got {text!r}")
    return vals  # type: ignore[return-value]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="bodiff stream",
        description="Online full-body poses from VR tracker frames (HMD + controllers): JSON "
        "lines on stdin, UDP datagrams, or a recorded session; one pose per frame out.",
        epilog="Record layouts: see bodiff_jax/vr_session.py; conventions and calibration: "
        "bodiff_jax/vr.py; output formats: bodiff_jax/commands/stream.py.",
    )
    m = p.add_argument_group("model")
    src = m.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", metavar="DIR", help="a training workdir or checkpoint step")
    src.add_argument("--random-tiny", action="store_true",
                     help="a tiny DiT with random weights (demo and tests; poses are noise)")
    m.add_argument("--no-ema", action="store_true", help="use the raw params, not the EMA")
    m.add_argument("--steps", type=int, default=50, help="respaced diffusion steps (default 50)")
    m.add_argument("--sampler", default="official", choices=("official", "ddim", "ddpm"))
    m.add_argument("--eta", type=float, default=0.0, help="DDIM eta")
    m.add_argument("--warm-start", action="store_true",
                   help="fast mode: start each window from the previous one, noised part-way")
    m.add_argument("--warm-start-frac", type=float, default=0.3,
                   help="fraction of the reverse steps a warm start runs (default 0.3)")
    m.add_argument("--seed", type=int, default=0, help="sampling seed (and --random-tiny init)")
    m.add_argument("--no-warmup", action="store_true",
                   help="do not compile before the first frame (the first pose is then slow)")

    i = p.add_argument_group("input")
    isrc = i.add_mutually_exclusive_group()
    isrc.add_argument("--input", metavar="FILE", help="replay a recorded session (.jsonl/.csv)")
    isrc.add_argument("--udp", metavar="HOST:PORT", help="listen for JSON datagrams")
    isrc.add_argument("--synthetic", type=int, metavar="SEED",
                      help="a synthetic motion rendered into --convention as input (with "
                      "--calibrate: after that long of the calibration pose)")
    i.add_argument("--synthetic-seconds", type=float, default=4.0)
    i.add_argument("--realtime", action="store_true",
                   help="replay --input/--synthetic at its own speed (default: fast as possible)")
    i.add_argument("--allow-remote", action="store_true", help="allow a non-loopback --udp host")
    i.add_argument("--idle-timeout", type=float, default=None,
                   help="UDP: stop after this many seconds without a datagram")
    i.add_argument("--input-format", default="auto", choices=vs.FORMATS)
    i.add_argument("--convention", default="openxr", choices=vr.CONVENTIONS)
    i.add_argument("--up", help="generic convention: the up axis (+x, -y, +z, ...)")
    i.add_argument("--forward", help="generic convention: the forward axis")
    i.add_argument("--quat-order", choices=vr.QUAT_ORDERS,
                   help="order of quaternion lists (default: xyzw for openxr/unity, else wxyz)")
    i.add_argument("--time-unit", default="s", choices=tuple(vs.TIME_UNITS))
    i.add_argument("--input-fps", type=float, default=60.0,
                   help="frame rate of records without a 't' field")
    i.add_argument("--fps", type=float, default=60.0, help="model frame rate (training: 60)")
    i.add_argument("--max-gap", type=float, default=0.5,
                   help="seconds a dropped device is interpolated/held before 'lost'")
    i.add_argument("--lookahead", type=float, default=None,
                   help="seconds to wait for late samples (interpolates dropouts; adds latency); "
                   "default 0 live, --max-gap for files")

    c = p.add_argument_group("calibration and device offsets")
    c.add_argument("--calibrate", type=float, default=0.0, metavar="SECONDS",
                   help="estimate scale, yaw and device rotation offsets from the first SECONDS "
                   "of a user standing still (see --calibration-pose)")
    c.add_argument("--calibration-pose", default="T", choices=("T", "A"))
    c.add_argument("--scale-from", default="head", choices=("head", "span"),
                   help="calibrated scale from the head height (floor known) or the wrist span")
    c.add_argument("--calibration", metavar="FILE", help="a calibration JSON to apply")
    c.add_argument("--save-calibration", metavar="FILE")
    c.add_argument("--scale", type=float, help="height scale (default height / user height)")
    c.add_argument("--height", type=float, help="user stature in metres (sets the scale)")
    c.add_argument("--yaw-deg", type=float, help="heading correction about the up axis")
    c.add_argument("--floor", type=float, help="floor height along the input's up axis")
    c.add_argument("--hmd-offset", type=_floats3, metavar="X,Y,Z",
                   help="head joint in the HMD frame (OpenXR axes, m; default 0,-0.06,0.08)")
    c.add_argument("--left-offset", type=_floats3, metavar="X,Y,Z",
                   help="left wrist in the left grip frame (default 0,0.07,0)")
    c.add_argument("--right-offset", type=_floats3, metavar="X,Y,Z",
                   help="right wrist in the right grip frame (default 0,0.07,0)")

    o = p.add_argument_group("output")
    o.add_argument("--out", metavar="FILE", help="write records here (default stdout)")
    o.add_argument("--format", default="jsonl", choices=("jsonl", "npy-stream"))
    o.add_argument("--rotations", default="6d", choices=ROTATIONS)
    o.add_argument("--positions-frame", default="training", choices=POSITION_FRAMES)
    o.add_argument("--digits", type=int, default=6, help="jsonl: decimals kept")
    o.add_argument("--gif", metavar="PATH", help="a skeleton animation (.gif/.mp4) at the end")
    o.add_argument("--gif-max-frames", type=int, default=900)
    o.add_argument("--max-frames", type=int, help="stop after this many poses")
    o.add_argument("--latency-every", type=int, default=60,
                   help="print the running latency every N frames (0: only the summary)")
    o.add_argument("--quiet", action="store_true", help="no messages but errors and the summary")
    return p


def build_adapter(args) -> vr.DeviceAdapter:
    conv = vr.convention(args.convention, up=args.up, forward=args.forward,
                         quat_order=args.quat_order)
    d2j = vr.DeviceToJoint().replace_offsets(head=args.hmd_offset, left=args.left_offset,
                                             right=args.right_offset)
    cal = vr.Calibration.load(args.calibration) if args.calibration else vr.Calibration()
    if args.scale is not None and args.height is not None:
        raise ValueError("give --scale or --height, not both")
    changes: dict[str, Any] = {}
    if args.scale is not None:
        changes["scale"] = args.scale
    if args.height is not None:
        changes["scale"] = vr.scale_for_height(args.height)
    if args.yaw_deg is not None:
        changes["yaw"] = math.radians(args.yaw_deg)
    if args.floor is not None:
        changes["floor"] = args.floor
    return vr.DeviceAdapter(conv, device_to_joint=d2j,
                            calibration=dataclasses.replace(cal, **changes))


def load_model(args):
    """(params, model_config, diffusion_config, description) from --checkpoint/--random-tiny."""
    import jax

    from bodiff_jax.diffusion.schedule import DiffusionConfig

    if args.random_tiny:
        from bodiff_jax import models
        from bodiff_jax.models import DiTConfig

        cfg = DiTConfig.tiny()
        params = models.init_params(jax.random.key(args.seed), cfg)
        return params, cfg, DiffusionConfig(), f"random tiny DiT (seed {args.seed})"
    from bodiff_jax.checkpoint import load_for_inference

    ema, params, exp = load_for_inference(args.checkpoint)
    which = "params" if args.no_ema else "EMA params"
    chosen = params if args.no_ema else ema
    return chosen, exp.model, exp.diffusion, f"{args.checkpoint} ({which})"


def make_streamer(args, params, model_config, diffusion_config):
    import jax

    from bodiff_jax.inference import Streamer

    return Streamer(params, model_config, steps=args.steps, sampler=args.sampler, eta=args.eta,
                    warm_start=args.warm_start, warm_start_frac=args.warm_start_frac,
                    key=jax.random.key(args.seed), diffusion_config=diffusion_config)


def warm_up(streamer, pushes: int = 2) -> float:
    """Compiles the Streamer's programs (cold and warm-start) on a T-pose signal, then resets
    it. Returns the seconds it took."""
    rot, pos = vr.reference_pose("T")
    idx = list(vr.sk.TRACKED_JOINTS)
    sig = vr.TrackerSignal(first_frame="zero_velocity")
    frame = sig.push(rot[idx], pos[idx]).astype(np.float32)
    t0 = time.perf_counter()
    for _ in range(pushes):
        np.asarray(streamer.push(frame))
    streamer.reset()
    return time.perf_counter() - t0


def _synthetic_lines(args, adapter: vr.DeviceAdapter) -> list[str]:
    """The synthetic motion as device records; with --calibrate, preceded by that long (plus
    0.2 s) of the calibration pose, so that the calibration has something to find."""
    motion = vs.synthetic_motion(args.synthetic, args.synthetic_seconds)
    rot, pos = motion["global_rotmats"], motion["positions"]
    if args.calibrate > 0:
        n0 = math.ceil((args.calibrate + 0.2) * 60)
        ref_rot, ref_pos = vr.reference_pose(args.calibration_pose)
        rot = np.concatenate([np.broadcast_to(ref_rot, (n0, 22, 3, 3)), rot])
        pos = np.concatenate([np.broadcast_to(ref_pos, (n0, 22, 3)), pos])
    plain = vr.DeviceAdapter(adapter.convention, device_to_joint=adapter.device_to_joint)
    p, q = vs.device_poses_from_motion(plain, rot, pos)
    return vs.session_jsonl_lines(np.arange(len(p)) / 60.0, p, q,
                                  quat_order=adapter.convention.quat_order, digits=7)


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")
    if args.convention == "generic" and (args.up is None or args.forward is None):
        parser.error("--convention generic needs --up and --forward (e.g. --up +z --forward +x)")
    if args.realtime and not (args.input or args.synthetic is not None):
        parser.error("--realtime applies to --input or --synthetic")
    if args.gif and not args.gif.lower().endswith((".gif", ".mp4")):
        parser.error(f"--gif must end with .gif or .mp4, got {args.gif!r}")
    quiet = args.quiet
    say: Callable[[str], None] = (lambda m: None) if quiet else _log
    messages = vs.Messages(say)
    try:
        adapter = build_adapter(args)
        if args.input and not os.path.isfile(args.input):
            raise ValueError(f"--input {args.input}: no such file")
        udp = (UdpSource(args.udp, allow_remote=args.allow_remote,
                         idle_timeout=args.idle_timeout, on_message=say) if args.udp else None)
    except (ValueError, OSError) as err:
        _log(f"error: {err}")
        return 2

    try:
        params, model_config, diffusion_config, desc = load_model(args)
    except (FileNotFoundError, ValueError) as err:
        _log(f"error: {err}")
        return 2
    streamer = make_streamer(args, params, model_config, diffusion_config)
    say(f"model: {desc}; sampler {args.sampler}, steps {args.steps}"
        + (f", warm start {args.warm_start_frac:g}" if args.warm_start else ""))
    if not args.no_warmup:
        say(f"compiled in {warm_up(streamer, 2 if args.warm_start else 1):.1f} s")

    with contextlib.ExitStack() as stack:
        if udp is not None:
            stack.callback(udp.close)
        return _run(args, adapter, streamer, udp, messages, say, stack)


def _open_lines(args, adapter, udp, say, stack) -> tuple[Iterable[tuple[str, str]], str]:
    """(lines as (text, where), format) of the chosen input."""
    fmt = args.input_format
    if args.input:
        fh = stack.enter_context(open(args.input, newline=""))  # noqa: SIM115
        if fmt == "auto" and args.input.lower().endswith(".csv"):
            fmt = "csv"
        return _lines_of(fh, args.input), fmt
    if args.synthetic is not None:
        lines = _synthetic_lines(args, adapter)
        return ((ln, f"synthetic:{n + 1}") for n, ln in enumerate(lines)), "jsonl"
    if udp is not None:
        say(f"listening on udp {udp.address[0]}:{udp.address[1]}")
        return iter(udp), "jsonl"
    return _lines_of(sys.stdin, "stdin"), fmt


def _open_writer(args, adapter, conv, stack):
    """The record writer. --out is written as the stream goes (flushed per record, so it can be
    followed live; an interrupted run leaves the complete records so far), not atomically."""
    binary = args.format == "npy-stream"
    if args.out:
        out = stack.enter_context(open(args.out, "wb" if binary else "w"))  # noqa: SIM115
    else:
        out = sys.stdout.buffer if binary else sys.stdout
    if not binary:
        return JsonlWriter(out, conv, digits=args.digits)
    return NpyStreamWriter(out, conv, meta={
        "fps": args.fps, "convention": adapter.convention.to_dict(),
        "positions_frame": args.positions_frame})


def _run(args, adapter, streamer, udp, messages, say, stack) -> int:
    quiet = args.quiet
    offline = bool(args.input) or args.synthetic is not None
    lookahead = args.lookahead if args.lookahead is not None else (args.max_gap if offline else 0.0)
    rparser = vs.RecordParser(quat_order=adapter.convention.quat_order, time_unit=args.time_unit,
                              input_fps=args.input_fps, messages=messages)
    resampler = vr.Resampler(fps=args.fps, lookahead=lookahead, max_gap=args.max_gap,
                             normal_gap=min(0.05, args.max_gap),
                             on_message=lambda m: messages(m, "tracking changes"))
    lines, fmt = _open_lines(args, adapter, udp, say, stack)

    def saved(cal, report):
        if args.save_calibration:
            cal.save(args.save_calibration, report=report)
            say(f"calibration saved to {args.save_calibration}")

    pipeline = StreamPipeline(streamer, adapter, calibrate_seconds=args.calibrate,
                              calibration_pose=args.calibration_pose, scale_from=args.scale_from,
                              on_message=say, on_calibrated=saved)
    conv = _Converter(args.rotations, args.positions_frame, lambda: pipeline.adapter)
    writer = _open_writer(args, adapter, conv, stack)
    stack.callback(writer.close)
    meter = LatencyMeter()
    gif_positions: list[np.ndarray] = []
    count = 0
    wall0: float | None = None
    t_first = 0.0

    def handle(frames: list[vr.DeviceFrame]) -> bool:
        nonlocal count, wall0, t_first
        for fr in frames:
            if args.realtime:
                if wall0 is None:
                    wall0, t_first = time.perf_counter(), fr.t
                delay = wall0 + (fr.t - t_first) - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            for rec in pipeline.push(fr):
                writer.write(rec)
                meter.add(model=rec.compute_ms, pipeline=rec.pipeline_ms)
                count += 1
                if args.gif:
                    gif_positions.append(conv.positions(rec))
                if not quiet and args.latency_every and count % args.latency_every == 0:
                    _log(meter.line(rec.frame))
                if args.max_frames is not None and count >= args.max_frames:
                    return False
        return True

    sniffed = fmt != "auto"
    try:
        for text, where in lines:
            if not sniffed:
                if not text.strip():
                    continue
                fmt, sniffed = vs.sniff_format("", text), True
            samples = (rparser.parse_json(text, where) if fmt == "jsonl"
                       else rparser.parse_csv_line(text, where))
            if not handle(vs.feed(resampler, samples)):
                break
        else:
            handle(resampler.flush())
            pipeline.finish()
    except KeyboardInterrupt:
        _log("interrupted")
    except BrokenPipeError:
        return 0
    except ValueError as err:  # a bad CSV header and the like
        _log(f"error: {err}")
        return 2
    writer.close()

    summary = meter.summary()
    lat = ", ".join(f"{k} mean {v['mean_ms']:.1f} ms, p95 {v['p95_ms']:.1f} ms"
                    for k, v in summary.items()) or "no frames"
    _log(f"{count} poses; {lat}; input: {messages.summary()}")
    if args.gif and gif_positions:
        from bodiff_jax.viz import animate_skeletons

        path = animate_skeletons([np.stack(gif_positions)], ["streamed"], args.gif,
                                 fps=min(30.0, args.fps), source_fps=args.fps,
                                 max_frames=args.gif_max_frames)
        say(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
