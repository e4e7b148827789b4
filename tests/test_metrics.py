"""Metrics against values worked out by hand (docs/REFERENCE.md section 10)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bodiff_jax.evaluation import metrics as M
from bodiff_jax.geometry import skeleton

FPS = 60.0
# Float64 throughout; hand values are exact up to round-off amplified at most by fps^3 ~ 2e5
# (jerk) on positions of order 1 m, i.e. ~1e-10 m/s^3; 1e-9 is comfortably above that.
TOL = 1e-9


def smooth_motion(t=20, seed=0):
    """A smooth (T, 22, 3) motion in metres and a (T, 22, 3) axis-angle pose."""
    rng = np.random.default_rng(seed)
    time = np.arange(t)[:, None, None] / FPS
    base = rng.normal(size=(1, 22, 3))
    freq = rng.uniform(0.5, 2.0, size=(1, 22, 3))
    pos = base + 0.1 * np.sin(2 * np.pi * freq * time)
    aa = rng.uniform(-1.0, 1.0, size=(1, 22, 3)) + 0.2 * np.sin(freq * time)
    return pos, aa


def test_perfect_prediction_scores_zero():
    pos, aa = smooth_motion()
    m = M.motion_metrics(pos, aa, pos, aa, fps=FPS)
    assert set(m) == set(M.METRIC_KEYS)
    assert all(isinstance(v, float) for v in m.values())
    for key, value in m.items():
        if key in ("jitter_km_s3", "gt_jitter_km_s3"):
            continue
        # geodesic goes through atan2 of round-off sized numbers: ~1e-14 rad
        assert abs(value) < 1e-6, key
    assert m["jitter_km_s3"] == pytest.approx(m["gt_jitter_km_s3"], abs=TOL)
    assert m["jitter_km_s3"] > 0


def test_constant_velocity_has_zero_jitter_and_cubic_has_known_jerk():
    t = 30
    time = np.arange(t)[:, None, None] / FPS  # seconds
    rng = np.random.default_rng(1)
    p0, v = rng.normal(size=(1, 22, 3)), rng.normal(size=(1, 22, 3))
    linear = p0 + v * time
    aa = np.zeros((t, 22, 3))
    m = M.motion_metrics(linear, aa, linear, aa, fps=FPS)
    # jerk of an affine motion vanishes; round-off: |p| ~ 3 m, eps 2e-16, times fps^3 = 2.2e5
    # and a factor 8 from the stencil -> ~1e-9 m/s^3 = 1e-12 km/s^3
    assert m["jitter_km_s3"] < 1e-9
    # p = a t^3: the third difference is exact for a cubic, jerk = 6 a (m/s^3)
    a = np.zeros((1, 22, 3))
    a[..., 0] = 2.0  # m/s^3 along x on every joint
    cubic = a * time**3
    m = M.motion_metrics(cubic, aa, linear, aa, fps=FPS)
    assert m["jitter_km_s3"] == pytest.approx(6 * 2.0 / 1000.0, rel=1e-9)  # round-off only


def test_constant_offset_gives_its_length_and_zero_velocity_error():
    pos, aa = smooth_motion()
    d = np.array([0.03, -0.04, 0.12])  # |d| = 0.13 m
    m = M.motion_metrics(pos + d, aa, pos, aa, fps=FPS)
    for key in (
        "mpjpe_cm",
        "hand_pe_cm",
        "upper_pe_cm",
        "lower_pe_cm",
        "lower_pe_nopelvis_cm",
        "root_pe_cm",
    ):
        assert m[key] == pytest.approx(13.0, abs=1e-9), key  # float64 round-off
    assert m["mpjve_cm_s"] == pytest.approx(0.0, abs=1e-9)  # (x+d)-(y+d) cancels to ~1e-15*fps
    assert m["jitter_km_s3"] == pytest.approx(m["gt_jitter_km_s3"], abs=1e-9)
    assert m["mpjre_deg"] == 0.0


def test_velocity_error_of_a_drift():
    pos, aa = smooth_motion()
    v = np.array([0.0, 0.3, 0.4])  # 0.5 m/s drift
    drift = pos + v * (np.arange(pos.shape[0])[:, None, None] / FPS)
    m = M.motion_metrics(drift, aa, pos, aa, fps=FPS)
    assert m["mpjve_cm_s"] == pytest.approx(50.0, rel=1e-9)  # round-off only
    # a drift is affine in time: it adds no jerk
    assert m["jitter_km_s3"] == pytest.approx(m["gt_jitter_km_s3"], abs=1e-9)


def test_mpjre_wraps_around_pi():
    t = 5
    gt = np.zeros((t, 22, 3))
    pred = np.zeros((t, 22, 3))
    gt[:, 1:] = -3.1
    pred[:, 1:] = 3.1
    pos = np.zeros((t, 22, 3))
    m = M.motion_metrics(pos, pred, pos, gt, fps=FPS)
    # every non-root component differs by 6.2 rad, wrapped to 2 pi - 6.2
    assert m["mpjre_deg"] == pytest.approx(math.degrees(2 * math.pi - 6.2), rel=1e-12)
    # one component only: the mean over the 21 x 3 components divides it by 63
    gt = np.zeros((t, 22, 3))
    pred = np.zeros((t, 22, 3))
    gt[:, 5, 1], pred[:, 5, 1] = -3.1, 3.1
    m = M.motion_metrics(pos, pred, pos, gt, fps=FPS)
    assert m["mpjre_deg"] == pytest.approx(math.degrees(2 * math.pi - 6.2) / 63, rel=1e-12)


def test_mpjre_and_geodesic_ignore_the_root():
    t = 4
    pos = np.zeros((t, 22, 3))
    gt = np.zeros((t, 22, 3))
    pred = gt.copy()
    pred[:, 0] = [0.5, -0.2, 1.0]
    m = M.motion_metrics(pos, pred, pos, gt, fps=FPS)
    assert m["mpjre_deg"] == 0.0 and m["geodesic_deg"] == pytest.approx(0.0, abs=1e-12)


def test_geodesic_angle_by_hand():
    t = 4
    pos = np.zeros((t, 22, 3))
    gt = np.zeros((t, 22, 3))
    pred = np.zeros((t, 22, 3))
    pred[:, 1:, 2] = 0.3  # 0.3 rad about z on every non-root joint
    m = M.motion_metrics(pos, pred, pos, gt, fps=FPS)
    assert m["geodesic_deg"] == pytest.approx(math.degrees(0.3), rel=1e-12)
    assert m["mpjre_deg"] == pytest.approx(math.degrees(0.3) / 3, rel=1e-12)
    # near pi: (pi - 0.01) about +x and about -x are 0.02 rad apart
    gt[:, 1:] = [math.pi - 0.01, 0, 0]
    pred[:, 1:] = [-(math.pi - 0.01), 0, 0]
    m = M.motion_metrics(pos, pred, pos, gt, fps=FPS)
    # atan2 form: accurate to ~1e-15 rad even at pi; 1e-9 relative is loose
    assert m["geodesic_deg"] == pytest.approx(math.degrees(0.02), rel=1e-9)
    assert m["mpjre_deg"] == pytest.approx(math.degrees(0.02) / 3, rel=1e-9)


@pytest.mark.parametrize(
    "joint, expected",
    [
        # error |d| = 1 cm on one joint: each group mean is 1 cm / group size or 0
        (
            20,
            {
                "hand_pe_cm": 1 / 2,
                "upper_pe_cm": 1 / 13,
                "lower_pe_cm": 0.0,
                "root_pe_cm": 0.0,
                "lower_pe_nopelvis_cm": 0.0,
                "mpjpe_cm": 1 / 22,
            },
        ),
        (
            0,
            {
                "hand_pe_cm": 0.0,
                "upper_pe_cm": 0.0,
                "lower_pe_cm": 1 / 9,
                "root_pe_cm": 1.0,
                "lower_pe_nopelvis_cm": 0.0,
                "mpjpe_cm": 1 / 22,
            },
        ),
        (
            7,
            {
                "hand_pe_cm": 0.0,
                "upper_pe_cm": 0.0,
                "lower_pe_cm": 1 / 9,
                "root_pe_cm": 0.0,
                "lower_pe_nopelvis_cm": 1 / 8,
                "mpjpe_cm": 1 / 22,
            },
        ),
        (
            15,
            {
                "hand_pe_cm": 0.0,
                "upper_pe_cm": 1 / 13,
                "lower_pe_cm": 0.0,
                "root_pe_cm": 0.0,
                "lower_pe_nopelvis_cm": 0.0,
                "mpjpe_cm": 1 / 22,
            },
        ),
    ],
)
def test_groups_select_the_right_joints(joint, expected):
    pos, aa = smooth_motion(t=6)
    pred = pos.copy()
    pred[:, joint, 1] += 0.01
    m = M.motion_metrics(pred, aa, pos, aa, fps=FPS)
    for key, value in expected.items():
        assert m[key] == pytest.approx(value, abs=1e-9), key  # round-off of 0.01 m on ~1 m


def test_group_definitions_match_reference():
    assert M.HAND_JOINTS == (20, 21)
    assert M.UPPER_JOINTS == (3, 6, 9) + tuple(range(12, 22))
    assert M.LOWER_JOINTS == (0, 1, 2, 4, 5, 7, 8, 10, 11)
    assert set(M.UPPER_JOINTS) | set(M.LOWER_JOINTS) == set(range(22))
    assert skeleton.LOWER_JOINTS_NO_PELVIS == M.LOWER_JOINTS_NO_PELVIS


def test_aggregate_is_the_mean_over_sequences_not_frames():
    pos_a, aa_a = smooth_motion(t=5, seed=1)
    pos_b, aa_b = smooth_motion(t=50, seed=2)
    ma = M.motion_metrics(pos_a + [0.01, 0, 0], aa_a, pos_a, aa_a)  # 1 cm
    mb = M.motion_metrics(pos_b + [0.03, 0, 0], aa_b, pos_b, aa_b)  # 3 cm
    agg = M.aggregate_metrics([ma, mb])
    # per-sequence mean: (1 + 3) / 2; a frame-weighted mean would give (5 + 150) / 55
    assert agg["mpjpe_cm"] == pytest.approx(2.0, abs=1e-9)
    assert agg["num_sequences"] == 2
    assert set(agg) == set(M.METRIC_KEYS) | {"num_sequences"}
    with pytest.raises(ValueError, match="different keys"):
        M.aggregate_metrics([ma, {"mpjpe_cm": 1.0}])
    with pytest.raises(ValueError, match="no sequences"):
        M.aggregate_metrics([])


def test_validation_errors():
    pos, aa = smooth_motion(t=6)
    with pytest.raises(ValueError, match="pred_positions"):
        M.motion_metrics(pos[:, :21], aa, pos, aa)
    with pytest.raises(ValueError, match="gt_pose_aa"):
        M.motion_metrics(pos, aa, pos, aa[:, :, :2])
    with pytest.raises(ValueError, match="frames"):
        M.motion_metrics(pos, aa, pos[:5], aa)
    with pytest.raises(ValueError, match="at least 4 frames"):
        M.motion_metrics(pos[:3], aa[:3], pos[:3], aa[:3])
    with pytest.raises(ValueError, match="fps"):
        M.motion_metrics(pos, aa, pos, aa, fps=0)
    bad = pos.copy()
    bad[2, 7, 1] = np.nan
    with pytest.raises(ValueError, match=r"gt_positions.*non-finite.*\(2, 7, 1\)"):
        M.motion_metrics(pos, aa, bad, aa)
    # (T, 66) axis-angle is accepted
    m = M.motion_metrics(pos, aa.reshape(6, 66), pos, aa)
    assert m["mpjre_deg"] == 0.0


@settings(max_examples=25, deadline=None)
@given(shift=st.lists(st.floats(-5, 5), min_size=3, max_size=3), seed=st.integers(0, 100))
def test_common_translation_changes_nothing(shift, seed):
    pos, aa = smooth_motion(t=8, seed=seed)
    pred = pos + np.random.default_rng(seed).normal(scale=0.02, size=pos.shape)
    a = M.motion_metrics(pred, aa, pos, aa)
    b = M.motion_metrics(pred + shift, aa, pos + shift, aa)
    for key in a:
        # positions up to 5 m: jerk amplifies round-off (1e-15 m) by ~2e5 -> ~1e-9 km/s^3
        assert a[key] == pytest.approx(b[key], rel=1e-6, abs=1e-6), key


def test_per_joint_error():
    pos, _ = smooth_motion(t=6)
    pred = pos.copy()
    pred[:, 3, 0] += 0.02
    e = M.per_joint_position_error_cm(pred, pos)
    assert e.shape == (22,)
    assert e[3] == pytest.approx(2.0, abs=1e-9) and np.delete(e, 3).max() == 0.0


def test_wrap_angle_range():
    x = np.array([-3 * np.pi, -np.pi, 0.0, np.pi, 3 * np.pi, 7.0])
    w = M.wrap_angle(x)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(w, [np.pi, np.pi, 0.0, np.pi, np.pi, 7.0 - 2 * np.pi], atol=1e-12)


def test_markdown_table():
    rows = {
        "BoDiffusion": {
            "jitter_km_s3": 0.49,
            "mpjve_cm_s": 14.39,
            "mpjpe_cm": 3.63,
            "mpjre_deg": 2.7,
            "fid": 0.056,
        },
        "AvatarPoser": {
            "jitter_km_s3": 1.53,
            "mpjve_cm_s": 28.23,
            "mpjpe_cm": 4.2,
            "mpjre_deg": 3.08,
        },
    }
    md = M.metrics_markdown(rows)
    lines = md.strip().splitlines()
    assert lines[0] == (
        "| Method | Jitter [km/s^3] | MPJVE [cm/s] | MPJPE [cm] | MPJRE [deg] "
        "| FID (bodiff extractor) |"
    )
    assert lines[2] == "| BoDiffusion | 0.49 | 14.39 | 3.63 | 2.70 | 0.056 |"
    assert lines[3] == "| AvatarPoser | 1.53 | 28.23 | 4.20 | 3.08 | - |"
    md2 = M.metrics_markdown(rows, columns=("mpjpe_cm", "num_sequences"))
    assert "sequences" in md2.splitlines()[0]


def test_markdown_formats_every_column_with_its_decimals():
    cols = tuple(M.COLUMN_INFO) + ("custom",)
    row = {c: 1.23456 for c in M.COLUMN_INFO} | {"num_sequences": 12, "custom": 2.5,
                                                 "root_pe_cm": 3}
    header, sep, line = M.metrics_markdown({"m": row}, columns=cols).splitlines()
    assert header == (
        "| Method | Jitter [km/s^3] | GT Jitter [km/s^3] | MPJVE [cm/s] | MPJPE [cm] "
        "| MPJRE [deg] | Geodesic [deg] | H-PE [cm] | U-PE [cm] | L-PE [cm] "
        "| L-PE no pelvis [cm] | Root-PE [cm] | FID (bodiff extractor) | sequences | custom |")
    assert sep == "|---|" + "---:|" * len(cols)
    # 2 decimals for the paper's metrics, 3 for FID and unknown keys, an integer count
    assert line == "| m | " + "1.23 | " * 10 + "3.00 | 1.235 | 12 | 2.500 |"  # an int too
    assert M.NON_ROOT_JOINTS == tuple(range(1, 22))


def test_metrics_need_four_frames_and_default_to_60_fps():
    pos, aa = smooth_motion(t=4)
    pred = pos + 0.01 * np.arange(4)[:, None, None] ** 2  # accelerating: velocity error
    m = M.motion_metrics(pred, aa, pos, aa)  # MIN_FRAMES = 4: one jerk sample
    assert m == M.motion_metrics(pred, aa, pos, aa, fps=60.0)
    assert m["mpjve_cm_s"] != M.motion_metrics(pred, aa, pos, aa, fps=30.0)["mpjve_cm_s"]
    assert M.MIN_FRAMES == 4
    assert M.motion_metrics(pred, aa, pos, aa, fps=1e-3)["mpjpe_cm"] == m["mpjpe_cm"]
    # the mean velocity error by hand: frame-to-frame offsets 0.01, 0.03, 0.05 m on each
    # coordinate of every joint, |.| = sqrt(3) times that, at 60 fps, in cm/s
    want = np.mean([0.01, 0.03, 0.05]) * math.sqrt(3) * 60 * 100
    assert m["mpjve_cm_s"] == pytest.approx(want, rel=1e-12)


def test_nonfinite_message_lists_the_frames_and_one_sequence_aggregates():
    pos, aa = smooth_motion(t=6)
    bad = pos.copy()
    bad[2, 7, 1] = bad[4, 0, 0] = np.inf
    with pytest.raises(ValueError, match=r"2 non-finite .*frames affected: \[2, 4\]$"):
        M.motion_metrics(bad, aa, pos, aa)
    m = M.motion_metrics(pos + 0.01, aa, pos, aa)
    agg = M.aggregate_metrics([m])  # a single sequence is its own mean
    assert agg == m | {"num_sequences": 1}
