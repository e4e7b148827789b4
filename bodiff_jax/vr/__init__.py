"""VR tracker input (HMD + two controllers) for online full-body poses.

Everything here is NumPy float64 on the host (a handful of 3x3 matrices a frame: no device
dispatch on the per-frame path). One concept a module:

=================  ==========================================================================
geometry           quaternion orders of device conventions (the rest: bodiff_jax.geometry.geometry_np)
conventions        the training frame; OpenXR / Unity / generic / smpl device conventions
adapter            device-to-joint mapping; `DeviceAdapter`: device poses <-> joint poses
calibration        `Calibration` (scale, yaw, floor, rotational offsets); `calibrate`
tracker_signal     `TrackerSignal`: the 54-D sparse signal one frame at a time
resample           `Resampler`: timestamped samples -> 60 fps frames; dropouts (held, lost)
records            JSON-lines / CSV record layouts -> samples; `Messages`
session            recorded session files: `read_session`, `write_session`
synthetic          a synthetic motion rendered into device poses / session records
sources            stdin / file lines, loopback UDP, lines -> frames, real-time replay
pipeline           `StreamPipeline`: frames -> poses (signal, Streamer, FK, calibration)
sinks              JSON-lines and npy-stream pose writers; `read_npy_stream`
latency            `LatencyMeter`
=================  ==========================================================================

This package re-exports the device layer (geometry, conventions, adapter, calibration, signal,
resampling) by name: ``from bodiff_jax import vr; vr.DeviceAdapter(vr.convention("unity"))``.
The I/O and streaming modules are imported by their own names
(``from bodiff_jax.vr.session import read_session``). The `bodiff stream` command is
`bodiff_jax.commands.stream`.
"""

from bodiff_jax.vr.adapter import (
    NOMINAL_DEVICE_TO_JOINT,
    NOMINAL_OFFSETS,
    DeviceAdapter,
    DeviceToJoint,
)
from bodiff_jax.vr.calibration import (
    FOOT_JOINT_HEIGHT,
    HEAD_JOINT_TO_CROWN,
    Calibration,
    CalibrationError,
    calibrate,
    reference_head_height,
    reference_pose,
    scale_for_height,
)
from bodiff_jax.vr.conventions import (
    CONVENTIONS,
    DEVICES,
    M_XR_TO_TRAIN,
    NUM_DEVICES,
    Y_UP_TO_Z_UP,
    Convention,
    convention,
    parse_axis,
)
from bodiff_jax.vr.geometry import QUAT_ORDERS, quat_to_order, reorder_quat
from bodiff_jax.vr.resample import (
    HELD,
    INTERPOLATED,
    LOST,
    OK,
    STATUS_NAMES,
    DeviceFrame,
    Resampler,
    resample_arrays,
    status_counts,
)
from bodiff_jax.vr.tracker_signal import TrackerSignal

__all__ = [
    "CONVENTIONS", "DEVICES", "FOOT_JOINT_HEIGHT", "HEAD_JOINT_TO_CROWN", "HELD", "INTERPOLATED",
    "LOST", "M_XR_TO_TRAIN", "NOMINAL_DEVICE_TO_JOINT", "NOMINAL_OFFSETS", "NUM_DEVICES", "OK",
    "QUAT_ORDERS", "STATUS_NAMES", "Y_UP_TO_Z_UP", "Calibration", "CalibrationError", "Convention",
    "DeviceAdapter", "DeviceFrame", "DeviceToJoint", "Resampler", "TrackerSignal",
    "calibrate", "convention", "parse_axis", "quat_to_order", "reference_head_height",
    "reference_pose", "reorder_quat", "resample_arrays", "scale_for_height", "status_counts",
]
