"""The streaming core: DeviceFrames -> full-body PoseRecords, one frame at a time.

Per frame: device poses -> tracked joints in the training frame (`DeviceAdapter`, calibrated)
-> the 54-D sparse frame (`TrackerSignal`) -> ``streamer.push`` (an `inference.Streamer` or
anything with ``push(sparse (54,)) -> (22, 6)`` and ``reset()``) -> local 6D rotations ->
forward kinematics on the default skeleton, translated so that the head joint sits on the
tracked head. The first frame has no predecessor (no rotation velocity) and gets no pose.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import numpy as np

from bodiff_jax.geometry import skeleton as sk
from bodiff_jax.geometry.geometry_np import forward_kinematics, sixd_to_matrix
from bodiff_jax.vr.adapter import DeviceAdapter
from bodiff_jax.vr.calibration import Calibration, CalibrationError, calibrate, reference_pose
from bodiff_jax.vr.resample import OK, DeviceFrame
from bodiff_jax.vr.tracker_signal import TrackerSignal


@dataclasses.dataclass
class PoseRecord:
    """One output frame: frame index, time t (s), status (3,) int8 per device (vr.STATUS_NAMES),
    sparse (54,) the model input, local6d (22, 6), positions (22, 3) (training frame, head on
    the tracked head), compute_ms (Streamer.push until the pose is on the host), pipeline_ms
    (device poses to pose record); dropped: frames skipped for overload so far (no pose),
    input_lost: input records missing so far (timestamp gaps, or the kernel's count of
    datagrams dropped when larger): `StreamStats`."""

    frame: int
    t: float
    status: np.ndarray
    sparse: np.ndarray
    local6d: np.ndarray
    positions: np.ndarray
    compute_ms: float
    pipeline_ms: float
    dropped: int = 0
    input_lost: int = 0


def pose_positions(local6d: np.ndarray, head_position: np.ndarray) -> np.ndarray:
    """Local 6D (22, 6) -> joint positions (22, 3) of the default skeleton (Gram-Schmidt
    decoding), translated so that the head joint sits at head_position (3,)."""
    _, pos = forward_kinematics(sixd_to_matrix(np.asarray(local6d, np.float64)))
    return pos + (np.asarray(head_position) - pos[sk.HEAD])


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
        adapter: DeviceAdapter,
        *,
        calibrate_seconds: float = 0.0,
        calibration_pose: str = "T",
        scale_from: str = "head",
        on_message: Callable[[str], None] | None = None,
        on_calibrated: Callable[[Calibration, dict], None] | None = None,
    ):
        self.streamer = streamer
        self.adapter = adapter
        self.signal = TrackerSignal(first_frame="skip")
        self.calibrate_seconds = float(calibrate_seconds)
        self.calibration_pose, self.scale_from = calibration_pose, scale_from
        self._msg = on_message or (lambda m: None)
        self._on_calibrated = on_calibrated
        self._calib_buffer: list[DeviceFrame] = []
        self.calibration_report: dict | None = None
        self.calibrating = self.calibrate_seconds > 0
        self.nonfinite = 0  # frames whose model input was not finite (skipped)

    def skip(self, frame: DeviceFrame) -> None:
        """A frame left out for overload: no model call and no pose, but the tracker signal
        sees it (the next frame's velocities are still one frame's). While calibrating it is
        calibrated on as usual (`push`)."""
        if self.calibrating:
            self.push(frame)
            return
        if frame.restart:
            self.signal.reset()
            self.streamer.reset()
        rot, pos = self.adapter.joints_from_devices(frame.positions, frame.quats)
        if np.all(np.isfinite(rot)) and np.all(np.isfinite(pos)):
            self.signal.push(rot, pos)

    def push(self, frame: DeviceFrame) -> list[PoseRecord]:
        """One DeviceFrame -> the PoseRecords it completes (none while calibrating; then one)."""
        if self.calibrating:
            return self._calibration_step(frame)
        rec = self._process(frame)
        return [] if rec is None else [rec]

    def finish(self) -> list[PoseRecord]:
        """The end of the input: the records still due (none if it ended while calibrating)."""
        if self.calibrating:
            self._msg(f"input ended while calibrating ({len(self._calib_buffer)} frames): no "
                      "calibration, nothing streamed")
        return []

    def _calibration_step(self, frame: DeviceFrame) -> list[PoseRecord]:
        buf = self._calib_buffer
        if frame.restart:
            buf.clear()
        if not buf or frame.t - buf[0].t + 1e-9 < self.calibrate_seconds:
            buf.append(frame)  # the calibration window: frames within the first seconds
            return []
        good = [f for f in buf if np.all(f.status == OK)]
        try:
            if len(good) < max(2, len(buf) // 2):
                raise CalibrationError("devices were not tracked during calibration")
            cal, report = calibrate(
                self.adapter,
                np.stack([f.positions for f in good]),
                np.stack([f.quats for f in good]),
                pose=self.calibration_pose,
                scale_from=self.scale_from,
            )
        except CalibrationError as err:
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

    def _process(self, frame: DeviceFrame) -> PoseRecord | None:
        t_start = time.perf_counter()
        if frame.restart:
            self.signal.reset()
            self.streamer.reset()
        rot, pos = self.adapter.joints_from_devices(frame.positions, frame.quats)
        if not (np.all(np.isfinite(rot)) and np.all(np.isfinite(pos))):
            return self._nonfinite(frame)
        sparse = self.signal.push(rot, pos)
        if sparse is None:
            return None
        if not np.all(np.isfinite(sparse.astype(np.float32))):  # beyond float32's range
            return self._nonfinite(frame)
        t_model = time.perf_counter()
        local6d = np.asarray(self.streamer.push(sparse.astype(np.float32)), np.float64)
        compute_ms = (time.perf_counter() - t_model) * 1e3
        positions = pose_positions(local6d, pos[0])
        return PoseRecord(frame.index, frame.t, frame.status.copy(), sparse, local6d, positions,
                          compute_ms, (time.perf_counter() - t_start) * 1e3)


    def _nonfinite(self, frame: DeviceFrame) -> None:
        """A frame whose joints or model input overflowed (the parser bounds device values, so
        only an extreme calibration gets here): no pose; the signal starts again."""
        self.nonfinite += 1
        if self.nonfinite <= 3:
            self._msg(f"frame {frame.index} (t={frame.t:.3f} s): the model input is not finite "
                      "(device values out of range): no pose")
        self.signal.reset()
        return None


@dataclasses.dataclass
class StreamStats:
    """Counts of a live stream: frames due (on the grid), poses out, frames dropped for
    overload (no pose), the largest backlog (frames due at once), and the input's counts
    (`sources.InputCounts`: records missing from timestamp gaps, kernel drops) when known."""

    due: int = 0
    poses: int = 0
    dropped: int = 0
    max_backlog: int = 0
    input: Any = None

    @property
    def input_lost(self) -> int:
        """Input records lost: the timestamp-gap count, or the kernel's count when larger."""
        if self.input is None:
            return 0
        kernel = self.input.kernel_dropped or 0
        return max(int(self.input.missing), int(kernel))

    def line(self) -> str:
        """A short progress part: '0 dropped (overload), 0 input lost'."""
        return f"{self.dropped} dropped (overload), {self.input_lost} input lost"


OVERLOAD_POLICIES = ("skip", "queue")


def stream_batches(
    pipeline: StreamPipeline,
    batches: Iterable[list[DeviceFrame]],
    *,
    policy: str = "queue",
    max_records: int | None = None,
    pacer=None,
    stats: StreamStats | None = None,
    on_message: Callable[[str], None] | None = None,
    behind_warning: int = 60,
    keep: int = 1,
) -> Iterator[PoseRecord]:
    """The records of batches of frames that became due together (`sources.device_frame_batches`).

    policy "skip" (latency bounded): of a batch only the frames of the newest `keep` input
    records (`sources.FrameBatch.record_starts`; of a plain list: the newest `keep` frames) go
    to the model, the older ones are dropped (`StreamPipeline.skip`: no pose, counted in stats.dropped), so a
    pose is never more than about `keep` model calls behind the input, and a stall shorter
    than keep frames costs no frame. "queue": every frame goes to the
    model (nothing dropped; when input comes faster than the model the latency grows, and a
    backlog of `behind_warning` frames is reported). Stops (without finish) once
    `max_records` are out. on_message: a callable(str) for the overload messages."""
    if policy not in OVERLOAD_POLICIES:
        raise ValueError(f"policy must be one of {OVERLOAD_POLICIES}, got {policy!r}")
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    stats = StreamStats() if stats is None else stats
    say = on_message or (lambda m: None)
    warned = False
    for batch in batches:
        stats.due += len(batch)
        stats.max_backlog = max(stats.max_backlog, len(batch))
        # the backlog is of input records: frames one record made due at once (a gap in the
        # input bridged) are no overload; a plain list counts each frame as a record's
        starts = getattr(batch, "record_starts", None) or range(len(batch))
        if policy == "skip" and len(starts) > keep and not pipeline.calibrating:
            cut = starts[-keep]
            stale, batch = batch[:cut], batch[cut:]
            for frame in stale:
                pipeline.skip(frame)
            stats.dropped += len(stale)
            say(f"overload: {len(starts)} records waiting at t={batch[-1].t:.3f} s (input "
                f"faster than the model): skipped to the newest {keep}, {len(stale)} frames "
                f"without a pose ({stats.dropped} dropped so far)")
        elif len(batch) >= behind_warning and not warned:
            warned = True
            say(f"falling behind: {len(batch)} frames due at once at t={batch[-1].t:.3f} s "
                "(input faster than the model; --overload skip keeps the latency bounded)")
        for frame in batch:
            if pacer is not None:
                pacer.wait(frame.t)
            for rec in pipeline.push(frame):
                rec.dropped, rec.input_lost = stats.dropped, stats.input_lost
                stats.poses += 1
                yield rec
                if max_records is not None and stats.poses >= max_records:
                    return
    yield from pipeline.finish()


def stream_records(
    pipeline: StreamPipeline,
    frames: Iterable[DeviceFrame],
    *,
    max_records: int | None = None,
    pacer=None,
) -> Iterator[PoseRecord]:
    """The records of frames as they come, then those of pipeline.finish(); stops (without
    finish) once `max_records` are out. pacer: an object with ``wait(t)`` called before each
    frame (`sources.RealtimePacer` replays at the frames' own speed), or None."""
    count = 0
    for frame in frames:
        if pacer is not None:
            pacer.wait(frame.t)
        for rec in pipeline.push(frame):
            yield rec
            count += 1
            if max_records is not None and count >= max_records:
                return
    yield from pipeline.finish()


def run_frames(pipeline: StreamPipeline, frames: Iterable[DeviceFrame]) -> list[PoseRecord]:
    """All records of an iterable of frames (then pipeline.finish())."""
    return list(stream_records(pipeline, frames))


def warm_up(streamer, pushes: int = 2) -> float:
    """Compiles the Streamer's programs (cold and warm-start) on a T-pose signal, then resets
    it. Returns the seconds it took."""
    rot, pos = reference_pose("T")
    idx = list(sk.TRACKED_JOINTS)
    sig = TrackerSignal(first_frame="zero_velocity")
    frame = sig.push(rot[idx], pos[idx]).astype(np.float32)
    t0 = time.perf_counter()
    for _ in range(pushes):
        np.asarray(streamer.push(frame))
    streamer.reset()
    return time.perf_counter() - t0
