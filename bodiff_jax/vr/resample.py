"""Timestamped device samples -> frames on a fixed-rate grid, with dropped-tracker handling.

`Resampler` puts timestamped device samples (any rate, any device order) on a 60 fps grid
(linear positions, slerp rotations) and handles dropouts: a missing, NaN or silent device is
interpolated across a gap (when the next sample is known) or held at its last good pose, for up
to ``max_gap`` seconds, then flagged lost (still held). Every frame carries a status per device:
ok / interpolated / held / lost (`STATUS_NAMES`). `resample_arrays` is the offline form.

`TimestampGuard` stands in front of a live Resampler: a record whose time is not a plausible
step from the stream's clock (1e308, a clock from another session, a forged jump) is held and
skipped unless the next records confirm the new timeline, so one bad record never rebuilds the
grid; it also counts the records missing from the input (timestamp gaps).
"""

from __future__ import annotations

import bisect
import collections
import dataclasses
import math
from collections.abc import Callable, Sequence

import numpy as np

from bodiff_jax.geometry.geometry_np import quaternion_normalize, quaternion_slerp
from bodiff_jax.vr.conventions import DEVICES

STATUS_NAMES: tuple[str, ...] = ("ok", "interpolated", "held", "lost")
OK, INTERPOLATED, HELD, LOST = 0, 1, 2, 3

_EPS_T = 1e-6  # seconds: timestamps this close are the same instant
MAX_BUFFERED = 4096  # samples kept per device (the oldest go first): memory stays bounded
# Largest |t| (seconds) taken as a clock: 317 years, so Unix time in seconds fits, and the
# grid t0 + k / fps still resolves 1e-6 s (float64 spacing near 1e10 is 2e-6 s; near 1e308 a
# whole frame step vanishes in rounding and the grid would never advance).
MAX_ABS_TIME = 1e10


def plausible_time(t: float) -> str | None:
    """Why t (seconds) cannot be a stream clock, or None when it can."""
    if not math.isfinite(t):
        return f"timestamp {t!r} is not finite"
    if abs(t) > MAX_ABS_TIME:
        return (f"timestamp {t:.6g} s is beyond +-{MAX_ABS_TIME:g} s (not a clock; is "
                "--time-unit right?)")
    return None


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
        self.dropped_bad_time = 0
        self._last_seen = [-math.inf] * 3  # the last sample of any kind (None included)
        # frames one frames() / flush() call may emit: the clock moves at most max_jump past
        # the grid (a longer jump restarts it), plus the lookahead; a bound on every loop
        self._max_emit = int(math.ceil((self.max_jump + self.lookahead) * self.fps)) + 2

    @property
    def clock(self) -> float:
        return self._clock

    def add(self, t: float, device: int, position=None, quat=None, *, where: str = "") -> bool:
        """Adds one sample; returns False if it was dropped (out of order, or a time that
        cannot be a clock: `plausible_time`)."""
        t = float(t)
        prefix = f"{where}: " if where else ""
        why = plausible_time(t)
        if why is not None:
            self.dropped_bad_time += 1
            self._msg(f"{prefix}{why}: dropped")
            return False
        if t <= self._last_t[device] + _EPS_T * 0.5:
            self.dropped_out_of_order += 1
            self._msg(f"{prefix}{DEVICES[device]} timestamp {t:.6f} s is not after "
                      f"{self._last_t[device]:.6f} s: dropped (out of order)")
            return False
        self._last_t[device] = t
        if self._t0 is not None and t > self._clock + self.max_jump:
            self._msg(f"{prefix}timestamps jump by {t - self._clock:.3f} s: restarting the frame "
                      "grid (every device must report again)")
            self._restart_grid(t)
        if self._t0 is None:
            self._t0 = t
        if position is not None and quat is not None:
            buf = self._samples[device]
            buf.append((t, np.asarray(position, np.float64), quaternion_normalize(quat)))
            if len(buf) > MAX_BUFFERED:  # a flood within the lookahead window
                del buf[: len(buf) - MAX_BUFFERED]
        self._clock = max(self._clock, t)
        self._last_seen[device] = t
        return True

    def restart(self) -> None:
        """Starts a new frame grid at the next sample (a new timeline, e.g. the sender's clock
        was reset backwards): the frames due so far come out first, then every device must
        report again; the sample times of the old timeline are forgotten."""
        if self._t0 is None:
            return
        self._restart_grid(None)
        self._last_t = [-math.inf] * 3
        self._last_seen = [-math.inf] * 3
        self._clock = -math.inf

    def _restart_grid(self, t0: float | None) -> None:
        self._pending.extend(self._emit(force=True))
        self._samples = [[], [], []]
        self._t0, self._k, self._restart = t0, 0, True
        self._waiting_reported = False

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
        for _ in range(self._max_emit):  # bounded: see _max_emit
            if not self._due(force):
                break
            f = self._make(self._t0 + self._k / self.fps)
            self._k += 1
            if f is not None:
                out.append(f)
        else:  # more frames due than the clock allows: skip the grid to the clock
            k = math.floor((self._clock - self._t0) * self.fps) + 1
            if k > self._k:
                self._msg(f"t={self._clock:.3f} s: the frame grid fell {k - self._k} frames "
                          "behind the clock: skipped ahead")
                self._k = k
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
        # tracking loss: records keep coming and say the device has no pose; an input gap: no
        # record at all for a while (the sender paused, datagrams were lost: see the counts)
        why = (" (no records: an input gap, not tracking loss)"
               if tk - self._last_seen[d] > self.normal_gap else "")
        if status == HELD:
            self._msg(f"{at}: {name} not tracked{why}: holding its last pose (up to "
                      f"{self.max_gap:g} s)")
        elif status == INTERPOLATED:
            self._msg(f"{at}: {name} missing{why}: interpolating across the gap")
        elif status == LOST:
            self._msg(f"{at}: {name} lost (no pose for more than {self.max_gap:g} s){why}: "
                      "holding its last pose, frames flagged 'lost'")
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


class TimestampGuard:
    """Checks the time of each input record against the stream's clock before its samples go
    to a Resampler: a pure function of the sequence of record times (no wall clock).

    admit(t, item, where) -> (items to pass on now, whether to restart the grid before them).
    A record is passed on when its time t is plausible (`plausible_time`) and within
    `max_step` seconds of the clock (the latest time passed on) either way (a slightly earlier
    one goes on for the Resampler to drop as out of order). A record further away is held:
    when the next records continue from it (`confirm` distinct times in all, each within
    max_step of the one before), the clock has moved: the held records are passed on, after a
    forward pause of up to `restart_beyond` seconds as they are (the Resampler holds, then
    loses the devices across the gap), else (a clock reset backwards, a longer jump) with
    restart=True (a new grid). When instead a record arrives back on the
    clock's timeline (or a different jump), the held ones are skipped with a message: a single
    wild time (1e308, a forged jump) is never a new grid. A real pause longer than max_step
    thus costs a delay of confirm - 1 records, not a frame.

    It also counts the records missing from the input: once `min_intervals` steps between
    records of one sender (`key`: whole frames, or one device's own records) are known, a step
    of more than 1.5 x their median adds round(step / median) - 1 to `missing` (datagrams lost,
    or the sender paused: told apart from tracking loss, where records keep coming), when the
    sender's rate is steady (the steps' interquartile range at most half their median).
    """

    def __init__(self, *, max_step: float = 0.25, confirm: int = 3, restart_beyond: float = 5.0,
                 min_intervals: int = 8, on_message: Callable[[str, str], None] | None = None):
        if not (max_step > 0 and confirm >= 1 and restart_beyond >= max_step):
            raise ValueError(f"need max_step > 0, confirm >= 1, restart_beyond >= max_step, got "
                             f"{max_step}, {confirm}, {restart_beyond}")
        self.max_step, self.confirm = float(max_step), int(confirm)
        self.restart_beyond, self.min_intervals = float(restart_beyond), int(min_intervals)
        self._msg = on_message or (lambda m, kind: None)
        self.clock: float | None = None
        self._held: list = []  # items of the records on a candidate timeline
        self._held_times: list[float] = []  # their distinct times
        self._held_where = ""
        # per source (a device's own records, or whole frames): its last time and recent steps
        self._last: dict = {}
        self._steps: dict[object, collections.deque] = {}
        self._held_key = None
        self.skipped = 0  # records skipped (implausible or unconfirmed times)
        self.missing = 0  # records missing from the input (timestamp gaps)
        self.restarts = 0

    _MAX_HELD = 64  # items held for a candidate timeline (a few records' samples)

    def admit(self, t: float, item, where: str = "", key=None) -> tuple[list, bool]:
        """key: what sent the record, for the gap count (a device index for a per-device
        record, None for a whole frame): the steps of one sender are compared."""
        t = float(t)
        prefix = f"{where}: " if where else ""
        why = plausible_time(t)
        if why is not None:
            self.skipped += 1
            self._msg(f"{prefix}{why}: skipped", "implausible timestamps")
            return [], False
        if self.clock is None:
            self.clock = t
            self._count_gap(key, t)
            return [item], False
        if abs(t - self.clock) <= self.max_step:
            self._drop_held(f"the next record ({where or f't={t:.3f} s'}) is back on the clock")
            self._count_gap(key, t)
            self.clock = max(self.clock, t)
            return [item], False
        # a jump: hold it as a candidate timeline, or continue one
        if self._held_times and 0 <= t - self._held_times[-1] <= self.max_step:
            if t - self._held_times[-1] > _EPS_T:
                self._held_times.append(t)
        else:
            self._drop_held("a different jump followed")
            self._held_times, self._held_where, self._held_key = [t], where, key
        if len(self._held) < self._MAX_HELD:
            self._held.append(item)
        if len(self._held_times) < self.confirm:
            return [], False
        held, self._held = self._held, []
        first, n = self._held_times[0], len(self._held_times)
        self._held_times = []
        jump = first - self.clock
        if 0 < jump <= self.restart_beyond:  # a pause: the Resampler holds / loses the devices
            self._msg(f"{prefix}the input resumed after a {jump:.3f} s gap ({n} records agree)",
                      "input gaps")
            self._count_gap(self._held_key, first, learn=False)
            self._last[self._held_key] = t
            self.clock = t
            return held, False
        self._msg(f"{prefix}the clock moved {jump:+.3f} s (from {self.clock:.3f} to {first:.3f} "
                  f"s; {n} records agree): restarting the frame grid", "clock jumps")
        self.clock = t
        self.restarts += 1
        self._last, self._steps = {self._held_key: t}, {}
        return held, True

    def _drop_held(self, reason: str) -> None:
        if not self._held_times:
            return
        n = len(self._held_times)
        self.skipped += len(self._held)
        start = self._held_times[0]
        self._msg(f"{self._held_where + ': ' if self._held_where else ''}timestamp {start:.6g} s "
                  f"is {start - self.clock:+.6g} s from the stream's clock ({self.clock:.3f} s; "
                  f"plausible: within {self.max_step:g} s) and {reason}: "
                  f"{len(self._held)} record(s) skipped" + (f" ({n} times)" if n > 1 else ""),
                  "implausible timestamps")
        self._held, self._held_times = [], []

    def _count_gap(self, key, t: float, *, learn: bool = True) -> None:
        """Counts the records of `key` missing before time t; learn: the step from its last
        record may be a typical one."""
        last = self._last.get(key)
        if last is None or t > last:
            self._last[key] = t
        if last is None or t - last <= _EPS_T:  # the first, a repeat, or an earlier one
            return
        step = t - last
        steps = self._steps.setdefault(key, collections.deque(maxlen=64))
        if len(steps) >= self.min_intervals:
            q25, typical, q75 = (float(v) for v in np.percentile(steps, [25, 50, 75]))
            # only a sender with a steady rate has a gap (records at random times have none)
            if step > 1.5 * typical and q75 - q25 <= 0.5 * typical:
                lost = int(round(step / typical)) - 1
                if lost > 0:
                    self.missing += lost
                    self._msg(f"t={t:.3f} s: {lost} input record(s) missing (a {step * 1e3:.0f} "
                              f"ms gap at a {typical * 1e3:.1f} ms input interval: datagrams "
                              "lost or the sender paused; not tracking loss)", "input gaps")
                    return  # a gap is not a typical step
        if learn:
            steps.append(step)
