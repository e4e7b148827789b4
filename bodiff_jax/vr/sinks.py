"""Output sinks of a pose stream: JSON lines, the npy-stream binary format, and OSC.

One record a frame:
* JSON lines (`JsonlWriter`): ``{"frame": k, "t": seconds, "status": {"head": "ok",
  "left": "held", "right": "ok"}, "rot6d": 22 x 6 (or "rot_aa": 22 x 3 with rotations "aa"),
  "positions": 22 x 3, "compute_ms": model time, "dropped": frames skipped for overload so
  far, "input_lost": input records lost so far}`` (the counts: `pipeline.StreamStats`). Rotations are local (root = global
  orientation in the training frame), 6D = the first two columns of R. Positions are metres in
  the training frame at the default skeleton's size (positions frame "training") or mapped back
  into the input convention's world at the user's size ("device").
* npy-stream (`NpyStreamWriter`): 8 bytes magic ``BDSTRM01``, a uint32 little-endian header
  length H, H bytes of UTF-8 JSON (fields and shapes, status names, joint names, t0, fps,
  frames), then one record per frame of ``record_floats`` little-endian float32 values: frame
  index, t - t0 (seconds), status (3 codes: 0 ok, 1 interpolated, 2 held, 3 lost), compute_ms,
  rotations (22 x 6 or 22 x 3), positions (22 x 3), dropped, input_lost (version 2; version 1
  ended at positions). `read_npy_stream` reads both (the header lists the fields).
* OSC (`OscSender`, python-osc, the `osc` extra): one UDP message a frame to HOST:PORT at the
  address ``/bodiff/pose`` (``--osc-address``), arguments in this order: frame (int32), t
  (float32, seconds), status of head, left, right (3 int32: 0 ok, 1 interpolated, 2 held, 3
  lost), compute_ms (float32), rotations (22 x 6 float32 for 6D, or 22 x 3 axis-angle radians,
  joint-major: joint 0's values first), positions (22 x 3 float32, metres, joint-major): 204
  arguments with 6D, 138 with axis-angle. docs/STREAM_OUTPUT.md has the same table.
* LSL (`LslSender`, pylsl, the `lsl` extra): one sample a frame on an outlet named NAME (type
  "Mocap", nominal rate --fps, float32 channels): the OSC arguments in the same order, as
  floats (204 or 138 channels); the LSL timestamp is the local clock when the pose was ready.
  LSL announces the stream on the local network (multicast discovery).

Writers flush per record (a live stream can be followed; an interrupted run leaves the complete
records so far), so they write to an open stream, not atomically.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Callable
from typing import Any, BinaryIO, TextIO

import numpy as np

from bodiff_jax.geometry import skeleton as sk
from bodiff_jax.errors import UserError
from bodiff_jax.geometry.geometry_np import matrix_to_axis_angle, sixd_to_matrix
from bodiff_jax.vr.conventions import DEVICES
from bodiff_jax.vr.pipeline import PoseRecord
from bodiff_jax.vr.resample import STATUS_NAMES
from bodiff_jax.vr.sources import parse_host_port

NPY_STREAM_MAGIC = b"BDSTRM01"
OSC_ADDRESS = "/bodiff/pose"
ROTATIONS = ("6d", "aa")
POSITION_FRAMES = ("training", "device")


class RecordConverter:
    """Record -> output arrays (rotations as 6D or axis-angle, positions in a frame).

    adapter_fn: returns the current DeviceAdapter (it changes once a calibration is found);
    used for positions frame "device" only."""

    def __init__(self, rotations: str, positions_frame: str, adapter_fn: Callable[[], Any]):
        if rotations not in ROTATIONS:
            raise ValueError(f"rotations must be one of {ROTATIONS}, got {rotations!r}")
        if positions_frame not in POSITION_FRAMES:
            raise ValueError(f"positions frame must be one of {POSITION_FRAMES}")
        self.rotations, self.positions_frame, self._adapter = rotations, positions_frame, adapter_fn

    def rot(self, rec: PoseRecord) -> np.ndarray:
        """The record's local rotations in the sink's layout: (22, 6) 6D or (22, 3) axis-angle."""
        if self.rotations == "6d":
            return rec.local6d
        return matrix_to_axis_angle(sixd_to_matrix(np.asarray(rec.local6d, np.float64)))

    def positions(self, rec: PoseRecord) -> np.ndarray:
        """The record's (22, 3) joint positions in the sink's frame (training or device)."""
        if self.positions_frame == "training":
            return rec.positions
        return self._adapter().positions_to_device(rec.positions)


class JsonlWriter:
    """One JSON object per line (flushed per record)."""

    def __init__(self, stream: TextIO, conv: RecordConverter, *, digits: int = 6):
        self.stream, self.conv, self.digits = stream, conv, digits

    def write(self, rec: PoseRecord) -> None:
        """Writes one record as a JSON line."""
        d = self.digits
        key = "rot6d" if self.conv.rotations == "6d" else "rot_aa"
        out = {
            "frame": int(rec.frame),
            "t": round(float(rec.t), 6),
            "status": {n: STATUS_NAMES[int(s)] for n, s in zip(DEVICES, rec.status)},
            key: np.round(self.conv.rot(rec), d).tolist(),
            "positions": np.round(self.conv.positions(rec), d).tolist(),
            "compute_ms": round(float(rec.compute_ms), 3),
            "dropped": int(rec.dropped),
            "input_lost": int(rec.input_lost),
        }
        self.stream.write(json.dumps(out, separators=(",", ":")) + "\n")
        self.stream.flush()

    def close(self) -> None:
        """Flushes (and closes the file it opened)."""
        self.stream.flush()


class NpyStreamWriter:
    """The npy-stream binary format (module docstring); the header is written with the first
    record (it holds t0)."""

    def __init__(self, stream: BinaryIO, conv: RecordConverter, *, meta: dict):
        self.stream, self.conv, self.meta = stream, conv, meta
        self.rot_shape = [22, 6] if conv.rotations == "6d" else [22, 3]
        self.fields = [("frame", []), ("t", []), ("status", [3]), ("compute_ms", []),
                       ("rot6d" if conv.rotations == "6d" else "rot_aa", self.rot_shape),
                       ("positions", [22, 3]), ("dropped", []), ("input_lost", [])]
        self.record_floats = sum(int(np.prod(s)) if s else 1 for _, s in self.fields)
        self.t0: float | None = None

    def _header(self, t0: float) -> bytes:
        head = {
            "format": "bodiff-npy-stream", "version": 2, "dtype": "<f4",
            "record_floats": self.record_floats,
            "fields": [{"name": n, "shape": s} for n, s in self.fields],
            "status_names": list(STATUS_NAMES), "devices": list(DEVICES),
            "joint_names": list(sk.JOINT_NAMES), "t0": t0,
            "rotations": "local (root: global orientation, training frame); 6D = first two "
                         "columns of R; aa = axis-angle radians",
            **self.meta,
        }
        body = json.dumps(head).encode()
        body += b" " * ((-(len(NPY_STREAM_MAGIC) + 4 + len(body))) % 16)
        return NPY_STREAM_MAGIC + struct.pack("<I", len(body)) + body

    def write(self, rec: PoseRecord) -> None:
        """Appends one record (the header first, at the first record)."""
        if self.t0 is None:
            self.t0 = float(rec.t)
            self.stream.write(self._header(self.t0))
        vals = np.concatenate([
            [rec.frame, rec.t - self.t0], rec.status.astype(np.float64), [rec.compute_ms],
            self.conv.rot(rec).reshape(-1), self.conv.positions(rec).reshape(-1),
            [rec.dropped, rec.input_lost]])
        self.stream.write(vals.astype("<f4").tobytes())
        self.stream.flush()

    def close(self) -> None:
        """Flushes (and closes the file it opened)."""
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
    raw = data[12 + hlen :]
    body = np.frombuffer(raw[: len(raw) // (4 * n) * (4 * n)], "<f4").reshape(-1, n)
    out, col = {}, 0
    for f in header["fields"]:
        size = int(np.prod(f["shape"])) if f["shape"] else 1
        arr = body[:, col : col + size]
        out[f["name"]] = arr.reshape((-1, *f["shape"])) if f["shape"] else arr[:, 0]
        col += size
    return header, out


class OscSender:
    """One OSC message a frame over UDP (layout in the module docstring).

    spec: "HOST:PORT"; a non-loopback host is refused unless allow_remote (it sends the user's
    motion over the network). Needs python-osc (`pip install 'bodiff-jax[osc]'`)."""

    def __init__(self, spec: str, *, address: str = OSC_ADDRESS, allow_remote: bool = False):
        try:
            from pythonosc.udp_client import SimpleUDPClient
        except ImportError:
            raise UserError("--osc needs python-osc: pip install 'bodiff-jax[osc]'") from None
        if not address.startswith("/") or any(c in address for c in " #*,?[]{}"):
            raise UserError(f"--osc-address {address!r}: an OSC address starts with '/' and has "
                            "no spaces or pattern characters")
        try:
            self.host, self.port = parse_host_port(spec, allow_remote=allow_remote)
        except ValueError as err:
            raise UserError(str(err).replace("--udp", "--osc")) from err
        self.address = address
        self._client = SimpleUDPClient(self.host, self.port)
        self.sent = 0

    @staticmethod
    def arguments(rec: PoseRecord, conv: RecordConverter) -> list:
        """The message's arguments for one record (ints and floats, see the docstring)."""
        rot = np.asarray(conv.rot(rec), np.float32).reshape(-1)
        pos = np.asarray(conv.positions(rec), np.float32).reshape(-1)
        return ([int(rec.frame), float(rec.t)] + [int(s) for s in rec.status]
                + [float(rec.compute_ms)] + rot.tolist() + pos.tolist())

    def send(self, rec: PoseRecord, conv: RecordConverter) -> None:
        """Sends one record as an OSC message."""
        self._client.send_message(self.address, self.arguments(rec, conv))
        self.sent += 1

    def close(self) -> None:
        """Releases the socket."""
        sock = getattr(self._client, "_sock", None)
        if sock is not None:
            sock.close()


class LslSender:
    """One LSL sample a frame (layout in the module docstring). Needs pylsl (`pip install
    'bodiff-jax[lsl]'`, a wheel that bundles liblsl)."""

    def __init__(self, name: str, *, rotations: str, fps: float, source_id: str = "bodiff"):
        try:
            import pylsl
        except (ImportError, RuntimeError, OSError) as err:  # RuntimeError: no liblsl found
            raise UserError(f"--lsl needs pylsl with its liblsl: pip install 'bodiff-jax[lsl]' "
                            f"({err})") from None
        if not name or any(c.isspace() for c in name):
            raise UserError(f"--lsl {name!r}: a stream name without spaces")
        self.channels = 6 + (22 * 6 if rotations == "6d" else 22 * 3) + 22 * 3
        info = pylsl.StreamInfo(name, "Mocap", self.channels, float(fps), "float32", source_id)
        desc = info.desc().append_child("channels")
        for label in lsl_channel_labels(rotations):
            desc.append_child("channel").append_child_value("label", label)
        self.name = name
        self._outlet = pylsl.StreamOutlet(info)
        self.sent = 0

    def send(self, rec: PoseRecord, conv: RecordConverter) -> None:
        """Pushes one record as an LSL sample (float32 channels, the OSC layout)."""
        self._outlet.push_sample([float(v) for v in OscSender.arguments(rec, conv)])
        self.sent += 1

    def close(self) -> None:
        """Releases the outlet."""
        self._outlet = None


def lsl_channel_labels(rotations: str) -> list[str]:
    """Channel labels of the LSL (and OSC) layout: frame, t, status_head/left/right,
    compute_ms, <joint>_r0.. (6 or 3 a joint), <joint>_x/_y/_z."""
    per = 6 if rotations == "6d" else 3
    labels = ["frame", "t", "status_head", "status_left", "status_right", "compute_ms"]
    labels += [f"{j}_r{k}" for j in sk.JOINT_NAMES for k in range(per)]
    labels += [f"{j}_{a}" for j in sk.JOINT_NAMES for a in "xyz"]
    return labels
