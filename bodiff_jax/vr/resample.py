"""Timestamped device samples -> frames on a fixed-rate grid, with dropped-tracker handling.

`Resampler` puts timestamped device samples (any rate, any device order) on a 60 fps grid
(linear positions, slerp rotations) and handles dropouts: a missing, NaN or silent device is
interpolated across a gap (when the next sample is known) or held at its last good pose, for up
to ``max_gap`` seconds, then flagged lost (still held). Every frame carries a status per device:
ok / interpolated / held / lost (`STATUS_NAMES`). `resample_arrays` is the offline form.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections.abc import Callable, Sequence

import numpy as np

from bodiff_jax.geometry_np import quaternion_normalize, quaternion_slerp
from bodiff_jax.vr.conventions import DEVICES

STATUS_NAMES: tuple[str, ...] = ("ok", "interpolated", "held", "lost")
OK, INTERPOLATED, HELD, LOST = 0, 1, 2, 3

_EPS_T = 1e-6  # seconds: timestamps this close are the same instant
MAX_BUFFERED = 4096  # samples kept per device (the oldest go first): memory stays bounded


@dataclasses.dataclass(frozen=True)
class DeviceFrame:
    """One frame on the output grid: index k, time t = t0 + k / fps (seconds), device
    positions (3, 3) and wxyz quaternions (3, 4) in the source convention, status (3,) int8
    (STATUS_NAMES), restart: the first frame after the grid restarted (a timestamp jump)."""

    index: int
    t: float
    positions: np.ndarray
    quats: np.ndarray
    status: np.ndarray
    restart: bool = False

    def status_names(self) -> dict[str, str]:
        return {d: STATUS_NAMES[int(s)] for d, s in zip(DEVICES, self.status)}


class Resampler:
    """Timestamped device samples (any rate and device order) -> frames on an `fps` grid.

    add(t, device, position (3,) | None, quat (4,) wxyz | None): a sample (None = the device
    reported no valid pose). Samples of one device must come in increasing time; an earlier
    or repeated time is dropped with a message. frames() returns the frames that are due:
    frame k (time t0 + k / fps, t0 = the first sample's time) once the latest sample time (the
    clock) reaches it plus `lookahead` (with no lookahead and the clock exactly at the frame's
    time: once every device has reported for that time); flush() returns the rest. Frames
    before every device has had a good sample are skipped (reported once).

    Per device at time t, with i the last good sample at or before t and j the next one:
    ok when t is within `normal_gap` of i, or i and j are at most normal_gap apart
    (interpolated linearly / by slerp); "interpolated" when i and j are further apart but at
    most `max_gap` (only possible once j has arrived: with lookahead, or when j arrives just
    in time); otherwise the last good pose is held ("held") until t - t_i exceeds `max_gap`,
    then "lost" (still held). A clock jump of more than `max_jump` seconds restarts the grid.
    """

    def __init__(
        self,
        *,
        fps: float = 60.0,
        lookahead: float = 0.0,
        normal_gap: float = 0.05,
        max_gap: float = 0.5,
        max_jump: float = 5.0,
        on_message: Callable[[str], None] | None = None,
    ):
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be positive, got {fps}")
        if not (0 <= lookahead and 0 < normal_gap <= max_gap and max_jump > max_gap):
            raise ValueError(f"need 0 <= lookahead, 0 < normal_gap <= max_gap < max_jump, got "
                             f"{lookahead}, {normal_gap}, {max_gap}, {max_jump}")
        self.fps, self.lookahead = float(fps), float(lookahead)
        self.normal_gap, self.max_gap = float(normal_gap), float(max_gap)
        self.max_jump = float(max_jump)
        self._msg = on_message or (lambda m: None)
        self._samples: list[list[tuple[float, np.ndarray, np.ndarray]]] = [[], [], []]
        self._last_t = [-math.inf] * 3
        self._t0: float | None = None
        self._k = 0  # next grid index
        self._index = 0  # next output frame index (continues over restarts)
        self._clock = -math.inf
        self._status = [OK] * 3
        self._waiting_reported = False
        self._restart = False
        self._pending: list[DeviceFrame] = []
        self.dropped_out_of_order = 0

    @property
    def clock(self) -> float:
        return self._clock

    def add(self, t: float, device: int, position=None, quat=None, *, where: str = "") -> bool:
        """Adds one sample; returns False if it was dropped (out of order)."""
        t = float(t)
        prefix = f"{where}: " if where else ""
        if t <= self._last_t[device] + _EPS_T * 0.5:
            self.dropped_out_of_order += 1
            self._msg(f"{prefix}{DEVICES[device]} timestamp {t:.6f} s is not after "
                      f"{self._last_t[device]:.6f} s: dropped (out of order)")
            return False
        self._last_t[device] = t
        if self._t0 is not None and t > self._clock + self.max_jump:
            self._msg(f"{prefix}timestamps jump by {t - self._clock:.3f} s: restarting the frame "
                      "grid (every device must report again)")
            self._pending.extend(self._emit(force=True))
            self._samples = [[], [], []]
            self._t0, self._k, self._restart = t, 0, True
            self._waiting_reported = False
        if self._t0 is None:
            self._t0 = t
        if position is not None and quat is not None:
            buf = self._samples[device]
            buf.append((t, np.asarray(position, np.float64), quaternion_normalize(quat)))
            if len(buf) > MAX_BUFFERED:  # a flood within the lookahead window
                del buf[: len(buf) - MAX_BUFFERED]
        self._clock = max(self._clock, t)
        return True

    def _due(self, force: bool) -> bool:
        if self._t0 is None:
            return False
        tk = self._t0 + self._k / self.fps
        if force:
            return tk <= self._clock + _EPS_T
        if tk + self.lookahead > self._clock + _EPS_T:
            return False
        if self.lookahead > 0 or self._clock > tk + _EPS_T:
            return True
        # the clock is exactly at tk: wait until every device has reported for tk (per-device
        # records of one instant arrive one by one) or a later sample arrives
        return all(t >= tk - _EPS_T for t in self._last_t)

    def frames(self) -> list[DeviceFrame]:
        """Frames that are due now (see the class docstring)."""
        out, self._pending = self._pending, []
        return out + self._emit(force=False)

    def flush(self) -> list[DeviceFrame]:
        """All remaining frames up to the clock (end of input)."""
        out, self._pending = self._pending, []
        return out + self._emit(force=True)

    def _emit(self, force: bool) -> list[DeviceFrame]:
        out = []
        while self._due(force):
            f = self._make(self._t0 + self._k / self.fps)
            self._k += 1
            if f is not None:
                out.append(f)
        return out

    def _make(self, tk: float) -> DeviceFrame | None:
        missing = [DEVICES[d] for d in range(3)
                   if not self._samples[d] or self._samples[d][0][0] > tk + _EPS_T]
        if missing:
            for s in self._samples:  # keep what frame tk and later frames can still use
                i = bisect.bisect_right([x[0] for x in s], tk + _EPS_T) - 1
                if i > 0:
                    del s[:i]
            if not self._waiting_reported:
                self._msg(f"t={tk:.3f} s: waiting for {', '.join(missing)} (no pose yet): "
                          "frames skipped until every device has reported")
                self._waiting_reported = True
            return None
        if self._waiting_reported:
            self._msg(f"t={tk:.3f} s: every device has reported; streaming")
            self._waiting_reported = False
        pos = np.empty((3, 3))
        quat = np.empty((3, 4))
        status = np.empty(3, np.int8)
        for d in range(3):
            pos[d], quat[d], status[d] = self._device_at(d, tk)
        frame = DeviceFrame(self._index, tk, pos, quat, status, self._restart)
        self._index += 1
        self._restart = False
        for d in range(3):
            if status[d] != self._status[d]:
                self._report_status(d, int(status[d]), tk, frame.index)
                self._status[d] = int(status[d])
        return frame

    def _device_at(self, d: int, tk: float):
        s = self._samples[d]
        times = [x[0] for x in s]
        i = bisect.bisect_right(times, tk + _EPS_T) - 1  # last good sample at or before tk
        ti, pi, qi = s[i]
        if i > 0:
            del s[:i]  # earlier samples are never needed again (tk only grows)
            i = 0
        since = tk - ti
        if since <= _EPS_T:
            return pi, qi, OK
        if len(s) > i + 1:
            tj, pj, qj = s[i + 1]
            gap = tj - ti
            if gap <= self.max_gap:
                frac = since / gap
                p = pi + frac * (pj - pi)
                q = quaternion_slerp(qi, qj, frac)
                return p, q, OK if gap <= self.normal_gap else INTERPOLATED
        if since <= self.normal_gap:
            return pi, qi, OK
        return pi, qi, HELD if since <= self.max_gap else LOST

    def _report_status(self, d: int, status: int, tk: float, index: int) -> None:
        name = DEVICES[d]
        at = f"t={tk:.3f} s (frame {index})"
        if status == HELD:
            self._msg(f"{at}: {name} not tracked: holding its last pose (up to {self.max_gap:g} s)")
        elif status == INTERPOLATED:
            self._msg(f"{at}: {name} missing: interpolating across the gap")
        elif status == LOST:
            self._msg(f"{at}: {name} lost (no pose for more than {self.max_gap:g} s): holding its "
                      "last pose, frames flagged 'lost'")
        else:
            self._msg(f"{at}: {name} tracked again")


def resample_arrays(
    times: np.ndarray,
    positions: np.ndarray,
    quats: np.ndarray,
    *,
    valid: np.ndarray | None = None,
    fps: float = 60.0,
    max_gap: float = 0.5,
    normal_gap: float = 0.05,
    on_message: Callable[[str], None] | None = None,
) -> list[DeviceFrame]:
    """Offline resampling of per-frame arrays: times (N,), positions (N, 3, 3), quats (N, 3, 4)
    wxyz, valid (N, 3) bool (default: finite) -> DeviceFrames at `fps` (lookahead = max_gap, so
    gaps up to max_gap are interpolated)."""
    times = np.asarray(times, np.float64)
    positions = np.asarray(positions, np.float64)
    quats = np.asarray(quats, np.float64)
    if valid is None:
        valid = np.isfinite(positions).all(-1) & np.isfinite(quats).all(-1)
    rs = Resampler(fps=fps, lookahead=max_gap, max_gap=max_gap, normal_gap=normal_gap,
                   on_message=on_message)
    out: list[DeviceFrame] = []
    for n in range(times.shape[0]):
        for d in range(3):
            ok = bool(valid[n, d])
            rs.add(times[n], d, positions[n, d] if ok else None, quats[n, d] if ok else None,
                   where=f"frame {n}")
        out.extend(rs.frames())
    out.extend(rs.flush())
    return out


def status_counts(frames: Sequence[DeviceFrame]) -> dict[str, dict[str, int]]:
    """Per device, how many frames had each status."""
    counts = {d: dict.fromkeys(STATUS_NAMES, 0) for d in DEVICES}
    for f in frames:
        for d, s in zip(DEVICES, f.status):
            counts[d][STATUS_NAMES[int(s)]] += 1
    return counts
