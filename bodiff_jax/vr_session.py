"""Compatibility name: the session readers and writers now live in `bodiff_jax.vr`.

Record layouts: `bodiff_jax.vr.records`; session files: `bodiff_jax.vr.session`; synthetic
test motions: `bodiff_jax.vr.synthetic`. Kept because benchmarks and tests import
``bodiff_jax.vr_session``; new code should import from those modules.
"""

from bodiff_jax import vr  # noqa: F401  (the old module exposed it as vr_session.vr)
from bodiff_jax.vr.records import (
    DEVICE_ALIASES,
    POS_KEYS,
    POSE_FIELDS,
    QUAT_KEYS,
    TIME_KEYS,
    TIME_UNITS,
    Messages,
    RecordParser,
    Sample,
)
from bodiff_jax.vr.session import (
    FORMATS,
    feed,
    frames_to_arrays,
    iter_samples,
    read_session,
    session_jsonl_lines,
    sniff_format,
    write_session,
)
from bodiff_jax.vr.synthetic import device_poses_from_motion, synthetic_motion

__all__ = [
    "DEVICE_ALIASES",
    "FORMATS",
    "POSE_FIELDS",
    "POS_KEYS",
    "QUAT_KEYS",
    "TIME_KEYS",
    "TIME_UNITS",
    "Messages",
    "RecordParser",
    "Sample",
    "device_poses_from_motion",
    "feed",
    "frames_to_arrays",
    "iter_samples",
    "read_session",
    "session_jsonl_lines",
    "sniff_format",
    "synthetic_motion",
    "write_session",
]
