"""Motion metrics of full-body pose estimation (AGRoL definitions, docs/REFERENCE.md section 10).

Everything here runs on host arrays with numpy in float64: metrics are computed once per test
sequence after sampling, so there is nothing to gain from tracing them, and float64 keeps the
jerk (a third difference times fps^3) free of round-off.

Per-sequence metrics come from :func:`motion_metrics`; a test set is summarised by
:func:`aggregate_metrics`, which averages the per-sequence values (the papers' protocol: a long
sequence counts as much as a short one). :func:`metrics_markdown` prints a table with the units
of the paper's Table 1.

Conventions: positions in metres (reported in cm), axis-angle in radians (reported in degrees),
60 fps by default. Joint groups (SMPL 22-joint indices):

=========  ==========================================  ==================================
key        joints                                      note
=========  ==========================================  ==================================
mpjpe      all 22
hand_pe    20, 21 (wrists)
upper_pe   3, 6, 9, 12-21
lower_pe   0, 1, 2, 4, 5, 7, 8, 10, 11                 AGRoL, with the pelvis
lower_pe_nopelvis  1, 2, 4, 5, 7, 8, 10, 11            BoDiffusion's own code
root_pe    0 (pelvis)
mpjre      1-21 (non-root), axis-angle components      differences wrapped to (-pi, pi]
geodesic   1-21 (non-root), angle of R_gt^T R_pred     the rotation-invariant error
=========  ==========================================  ==================================
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from bodiff_jax.geometry.geometry_np import axis_angle_to_matrix, geodesic_angle
from bodiff_jax.geometry.skeleton import (  # numpy-only modules: metrics stay free of jax
    HAND_JOINTS,
    LOWER_JOINTS,
    LOWER_JOINTS_NO_PELVIS,
    NUM_JOINTS,
    PELVIS,
    UPPER_JOINTS,
)

MIN_FRAMES = 4  # the jerk needs four consecutive frames
ROOT_JOINT = PELVIS
NON_ROOT_JOINTS: tuple[int, ...] = tuple(range(1, NUM_JOINTS))

# The keys motion_metrics returns, in a stable order.
METRIC_KEYS: tuple[str, ...] = (
    "mpjre_deg",
    "mpjpe_cm",
    "mpjve_cm_s",
    "jitter_km_s3",
    "gt_jitter_km_s3",
    "hand_pe_cm",
    "upper_pe_cm",
    "lower_pe_cm",
    "lower_pe_nopelvis_cm",
    "root_pe_cm",
    "geodesic_deg",
)

# Column key -> (Markdown header with units, decimals). "fid" is filled in by the FID module.
COLUMN_INFO: dict[str, tuple[str, int]] = {
    "jitter_km_s3": ("Jitter [km/s^3]", 2),
    "gt_jitter_km_s3": ("GT Jitter [km/s^3]", 2),
    "mpjve_cm_s": ("MPJVE [cm/s]", 2),
    "mpjpe_cm": ("MPJPE [cm]", 2),
    "mpjre_deg": ("MPJRE [deg]", 2),
    "geodesic_deg": ("Geodesic [deg]", 2),
    "hand_pe_cm": ("H-PE [cm]", 2),
    "upper_pe_cm": ("U-PE [cm]", 2),
    "lower_pe_cm": ("L-PE [cm]", 2),
    "lower_pe_nopelvis_cm": ("L-PE no pelvis [cm]", 2),
    "root_pe_cm": ("Root-PE [cm]", 2),
    "fid": ("FID (bodiff extractor)", 3),
    "num_sequences": ("sequences", 0),
}
# The paper's Table 1 columns.
TABLE1_COLUMNS: tuple[str, ...] = ("jitter_km_s3", "mpjve_cm_s", "mpjpe_cm", "mpjre_deg", "fid")


# ----------------------------------------------------------------------------- validation


def _as_positions(x, name: str) -> np.ndarray:
    """(T, 22, 3) float64 or ValueError naming the argument."""
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(f"{name}: expected shape (T, {NUM_JOINTS}, 3), got {arr.shape}")
    return arr


def _as_pose_aa(x, name: str) -> np.ndarray:
    """(T, 22, 3) float64 from (T, 22, 3) or (T, 66), or ValueError naming the argument."""
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim == 2 and arr.shape[1] == NUM_JOINTS * 3:
        arr = arr.reshape(arr.shape[0], NUM_JOINTS, 3)  # (T, 66) -> (T, 22, 3)
    if arr.ndim != 3 or arr.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(
            f"{name}: expected axis-angle of shape (T, {NUM_JOINTS}, 3) or (T, "
            f"{NUM_JOINTS * 3}), got {arr.shape}"
        )
    return arr


def _check_finite(arr: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))
        frames = np.unique(bad[:, 0])
        raise ValueError(
            f"{name}: {len(bad)} non-finite values (NaN/inf), first at index "
            f"{tuple(int(i) for i in bad[0])}; frames affected: {frames[:10].tolist()}"
            + (" ..." if len(frames) > 10 else "")
        )


# ----------------------------------------------------------------------------- building blocks


def wrap_angle(x: np.ndarray) -> np.ndarray:
    """Wrap angles (radians) to (-pi, pi]."""
    x = np.asarray(x, dtype=np.float64)
    return np.pi - np.mod(np.pi - x, 2.0 * np.pi)


def jerk(positions: np.ndarray, fps: float) -> np.ndarray:
    """Third finite difference times fps^3. (T, J, 3) m -> (T-3, J, 3) m/s^3."""
    p = positions
    return (p[3:] - 3.0 * p[2:-1] + 3.0 * p[1:-2] - p[:-3]) * fps**3


def velocity(positions: np.ndarray, fps: float) -> np.ndarray:
    """First finite difference times fps. (T, J, 3) m -> (T-1, J, 3) m/s."""
    return (positions[1:] - positions[:-1]) * fps


def per_joint_position_error_cm(pred_positions, gt_positions) -> np.ndarray:
    """Mean joint distance per joint over the frames. (T, 22, 3) x2 metres -> (22,) cm.

    For :func:`bodiff_jax.io.viz.plot_per_joint_error`.
    """
    pred = _as_positions(pred_positions, "pred_positions")
    gt = _as_positions(gt_positions, "gt_positions")
    if pred.shape != gt.shape:
        raise ValueError(f"pred_positions {pred.shape} and gt_positions {gt.shape} differ")
    _check_finite(pred, "pred_positions")
    _check_finite(gt, "gt_positions")
    return np.linalg.norm(pred - gt, axis=-1).mean(axis=0) * 100.0


# ----------------------------------------------------------------------------- metrics


def motion_metrics(
    pred_positions,
    pred_pose_aa,
    gt_positions,
    gt_pose_aa,
    fps: float = 60.0,
) -> dict[str, float]:
    """The metrics of one sequence.

    Args:
      pred_positions: (T, 22, 3) predicted world joint positions, metres (head-aligned as the
        evaluation protocol places them).
      pred_pose_aa: (T, 22, 3) or (T, 66) predicted local axis-angle, radians, root first.
      gt_positions: (T, 22, 3) ground-truth joint positions, metres.
      gt_pose_aa: (T, 22, 3) or (T, 66) ground-truth local axis-angle.
      fps: frame rate of the sequence (60 on protocol 1).

    Returns:
      dict of python floats with the keys of METRIC_KEYS (units in the names; ``_km_s3`` is
      km/s^3, ``_cm_s`` is cm/s).

    Raises:
      ValueError: wrong shapes, mismatched lengths, T < MIN_FRAMES, fps <= 0, or a NaN/inf in
        an input (the message names the argument and the first bad index).
    """
    pred_p = _as_positions(pred_positions, "pred_positions")
    gt_p = _as_positions(gt_positions, "gt_positions")
    pred_a = _as_pose_aa(pred_pose_aa, "pred_pose_aa")
    gt_a = _as_pose_aa(gt_pose_aa, "gt_pose_aa")
    num_frames = pred_p.shape[0]
    for name, arr in (("gt_positions", gt_p), ("pred_pose_aa", pred_a), ("gt_pose_aa", gt_a)):
        if arr.shape[0] != num_frames:
            raise ValueError(
                f"{name} has {arr.shape[0]} frames but pred_positions has {num_frames}"
            )
    if num_frames < MIN_FRAMES:
        raise ValueError(
            f"a sequence needs at least {MIN_FRAMES} frames for the jitter, got {num_frames}"
        )
    if not (isinstance(fps, (int, float, np.floating, np.integer)) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    for name, arr in (
        ("pred_positions", pred_p),
        ("gt_positions", gt_p),
        ("pred_pose_aa", pred_a),
        ("gt_pose_aa", gt_a),
    ):
        _check_finite(arr, name)
    fps = float(fps)

    joint_err = np.linalg.norm(pred_p - gt_p, axis=-1)  # (T, 22) metres

    def group(joints: Sequence[int]) -> float:
        return float(joint_err[:, list(joints)].mean() * 100.0)

    # MPJRE: component-wise axis-angle differences of the non-root joints, wrapped.
    aa_diff = wrap_angle(gt_a[:, 1:] - pred_a[:, 1:])  # (T, 21, 3)
    mpjre = float(np.abs(aa_diff).mean() * 180.0 / math.pi)

    # Geodesic angle between the local rotations of the non-root joints.
    geo = geodesic_angle(
        axis_angle_to_matrix(gt_a[:, 1:]), axis_angle_to_matrix(pred_a[:, 1:])
    )  # (T, 21)
    geodesic = float(geo.mean() * 180.0 / math.pi)

    vel_err = np.linalg.norm(velocity(pred_p, fps) - velocity(gt_p, fps), axis=-1)
    jitter_pred = np.linalg.norm(jerk(pred_p, fps), axis=-1)  # (T-3, 22) m/s^3
    jitter_gt = np.linalg.norm(jerk(gt_p, fps), axis=-1)

    return {
        "mpjre_deg": mpjre,
        "mpjpe_cm": float(joint_err.mean() * 100.0),
        "mpjve_cm_s": float(vel_err.mean() * 100.0),
        "jitter_km_s3": float(jitter_pred.mean() / 1000.0),
        "gt_jitter_km_s3": float(jitter_gt.mean() / 1000.0),
        "hand_pe_cm": group(HAND_JOINTS),
        "upper_pe_cm": group(UPPER_JOINTS),
        "lower_pe_cm": group(LOWER_JOINTS),
        "lower_pe_nopelvis_cm": group(LOWER_JOINTS_NO_PELVIS),
        "root_pe_cm": group((ROOT_JOINT,)),
        "geodesic_deg": geodesic,
    }


def aggregate_metrics(per_sequence: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Mean of each metric over sequences (each sequence weighs the same), plus num_sequences.

    Every dict must have the same keys (a missing key would silently bias the mean). Values
    that are None or NaN raise.
    """
    per_sequence = list(per_sequence)
    if not per_sequence:
        raise ValueError("aggregate_metrics: no sequences to aggregate")
    keys = list(per_sequence[0].keys())
    for i, row in enumerate(per_sequence):
        if set(row.keys()) != set(keys):
            missing = sorted(set(keys) - set(row.keys()))
            extra = sorted(set(row.keys()) - set(keys))
            raise ValueError(
                f"aggregate_metrics: sequence {i} has different keys (missing {missing}, "
                f"extra {extra})"
            )
    out: dict[str, float] = {}
    for key in keys:
        if key == "num_sequences":
            continue
        values = np.asarray([row[key] for row in per_sequence], dtype=np.float64)
        if not np.all(np.isfinite(values)):
            bad = int(np.argmax(~np.isfinite(values)))
            raise ValueError(f"aggregate_metrics: {key} of sequence {bad} is {values[bad]}")
        out[key] = float(values.mean())
    out["num_sequences"] = len(per_sequence)
    return out


def _format_value(value, decimals: int) -> str:
    if value is None:
        return "-"
    if isinstance(value, (int, np.integer)) and decimals == 0:
        return str(int(value))
    value = float(value)
    if not math.isfinite(value):
        return str(value)
    return f"{value:.{decimals}f}"


def metrics_markdown(
    rows: Mapping[str, Mapping[str, float]],
    columns: Sequence[str] = TABLE1_COLUMNS,
    *,
    method_header: str = "Method",
) -> str:
    """A Markdown table, one row per method, units in the headers like the paper's Table 1.

    Args:
      rows: method name -> metrics dict (e.g. the output of aggregate_metrics, optionally with
        an "fid" entry). A column a method lacks is shown as "-".
      columns: metric keys in display order (default: Jitter, MPJVE, MPJPE, MPJRE, FID).
        Keys not in COLUMN_INFO are shown under their own name with 3 decimals.

    Returns:
      the table as a string ending with a newline.
    """
    if not rows:
        raise ValueError("metrics_markdown: no rows")
    headers = [method_header] + [COLUMN_INFO.get(c, (c, 3))[0] for c in columns]
    lines = [
        "| " + " | ".join(headers) + " |",
        "|" + "|".join(["---"] + ["---:"] * len(columns)) + "|",
    ]
    for method, metrics in rows.items():
        cells = [str(method)]
        for c in columns:
            cells.append(_format_value(metrics.get(c), COLUMN_INFO.get(c, (c, 3))[1]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
