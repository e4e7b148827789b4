"""Tests of the bundled synthetic motion set: file layout, determinism, and realism figures
(foot skating, joint limits, speeds, bone lengths, ground contact, head height) measured on a
few short sequences, plus a check that the legs are not a function of the current trackers.

Positions come from the project's own forward kinematics (bodiff_jax.geometry.kinematics, float64) on
the written axis-angle poses, so the checks see exactly what a loader would.
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import numpy as np
import pytest

from bodiff_jax.geometry import rotations
from bodiff_jax.data.synthetic import plan as synth_plan, motion_set as synthetic
from bodiff_jax.data.amass import load_amass_sequence, read_split_file
from bodiff_jax.geometry.kinematics import forward_kinematics
from bodiff_jax.geometry.skeleton import SMPL_PARENTS, default_rest_offsets

FPS = 60.0
ACT = {name: i for i, name in enumerate(synthetic.ACTIVITIES)}
SHORT = synthetic.SyntheticConfig(min_seconds=2.0, max_seconds=3.0)


def kinematics(seq: dict):
    """(T, 22, 3, 3) local, (T, 22, 3, 3) global rotations, (T, 22, 3) positions (Z-up)."""
    n = seq["poses"].shape[0]
    pad = -n % 4096  # one padded shape for every test here: FK compiles once
    aa = np.pad(seq["poses"][:, :66].reshape(n, 22, 3), ((0, pad), (0, 0), (0, 0)))
    trans = np.pad(seq["trans"], ((0, pad), (0, 0)))
    with jax.enable_x64(True):
        local = rotations.axis_angle_to_matrix(aa)
        glob, pos = forward_kinematics(local, default_rest_offsets(), root_translation=trans)
        return np.asarray(local)[:n], np.asarray(glob)[:n], np.asarray(pos)[:n]


def concat(seqs: list[dict]) -> dict:
    """Sequences joined frame-wise (FK is per frame, so one call serves them all)."""
    keys = ("poses", "trans", "activity", "foot_contact")
    out = {k: np.concatenate([s[k] for s in seqs]) for k in keys}
    out["start"] = np.cumsum([0] + [len(s["poses"]) for s in seqs])
    return out


@pytest.fixture(scope="module")
def mixed():
    """Six 5-8 s sequences of the default activity mix, with their FK."""
    config = synthetic.SyntheticConfig(min_seconds=5.0, max_seconds=8.0)
    seqs = [synthetic.generate_sequence(seed, config) for seed in range(6)]
    data = concat(seqs)
    data["local"], data["global"], data["pos"] = kinematics(data)
    return data


def per_seq_diff(data, x):
    """x[t+1] - x[t] within sequences (pairs straddling two sequences dropped)."""
    d = np.diff(x, axis=0)
    keep = np.ones(len(d), dtype=bool)
    keep[data["start"][1:-1] - 1] = False
    return d[keep], keep


def test_amass_layout():
    seq = synthetic.generate_sequence(3, SHORT)
    n = seq["poses"].shape[0]
    assert 2.0 * FPS - 1 <= n <= 3.0 * FPS + 1
    assert seq["poses"].shape == (n, 156) and seq["poses"].dtype == np.float64
    assert seq["trans"].shape == (n, 3) and seq["trans"].dtype == np.float64
    assert seq["betas"].shape == (16,) and not seq["betas"].any()
    assert seq["dmpls"].shape == (n, 8) and not seq["dmpls"].any()
    assert str(seq["gender"]) == "male" and float(seq["mocap_framerate"]) == 60.0
    assert not seq["poses"][:, 66:].any()  # hands at rest
    assert seq["activity"].shape == (n,) and seq["foot_contact"].shape == (n, 2)
    assert np.isfinite(seq["poses"]).all() and np.isfinite(seq["trans"]).all()


def test_deterministic_per_seed():
    a = synthetic.generate_sequence(11, SHORT)
    b = synthetic.generate_sequence(11, SHORT)
    c = synthetic.generate_sequence(12, SHORT)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert a["poses"].shape != c["poses"].shape or not np.allclose(a["poses"], c["poses"])


def test_z_up_world_like_amass(mixed):
    # the root orientation carries SMPL's Y-up into the Z-up world: the body's up axis
    # (global rotation of the pelvis applied to SMPL +Y) points along world +Z
    up = mixed["global"][:, 0] @ np.array([0.0, 1.0, 0.0])
    assert np.median(up[:, 2]) > 0.95  # pelvis tilt stays moderate (median cos > 0.95)
    head_above = mixed["pos"][:, 15, 2] - mixed["pos"][:, 0, 2]
    assert (head_above > 0.2).all()  # even bent over to pick up, the head stays above the pelvis


def test_bone_lengths_constant(mixed):
    pos = mixed["pos"]
    bones = np.linalg.norm(pos[:, 1:] - pos[:, list(SMPL_PARENTS[1:])], axis=-1)
    rest = np.linalg.norm(default_rest_offsets()[1:], axis=-1)
    # rigid by construction: only float64 round-off separates them
    np.testing.assert_allclose(bones, np.broadcast_to(rest, bones.shape), atol=1e-9)


def test_feet_on_the_ground(mixed):
    z = mixed["pos"][..., 2]
    assert z.min() > -1e-6  # no joint below the floor (float round-off only)
    feet = z[:, [10, 11]]
    contact = mixed["foot_contact"]
    # planted feet sit exactly on z = 0; ground = foot joint height at rest
    np.testing.assert_allclose(feet[contact], 0.0, atol=1e-9)
    for s, e in zip(mixed["start"][:-1], mixed["start"][1:]):
        assert feet[s:e].min() < 1e-6  # someone stands on the floor in every sequence


def test_stance_feet_do_not_slide(mixed):
    feet = mixed["pos"][:, [10, 11]]
    step, keep = per_seq_diff(mixed, feet[..., :2])
    dist = np.linalg.norm(step, axis=-1)  # (T-1, 2) metres per frame
    c = mixed["foot_contact"]
    planted = (c[1:] & c[:-1])[keep]
    assert planted.mean() > 0.3
    assert dist[planted].max() < 1e-6  # pinned by construction (round-off only)
    # detector-based, as one would measure real data: foot below 3 cm and slower than
    # 1 m/s (1.7 cm/frame) on both frames; the AGRoL-style skating figure per contact frame
    z = mixed["pos"][:, [10, 11], 2]
    low = ((z[1:] < 0.03) & (z[:-1] < 0.03))[keep]
    contact = low & (dist * FPS < 1.0)
    skate_cm = 100 * dist[contact].mean()
    assert skate_cm < 0.5, skate_cm  # mean < 0.5 cm per contact frame (measured ~0.04)


# upper bounds (degrees) on each joint's rotation from the rest pose: generous human ranges
LIMITS = {3: 30, 6: 30, 9: 30, 12: 45, 15: 60, 13: 35, 14: 35, 1: 140, 2: 140, 7: 60, 8: 60,
          10: 50, 11: 50, 16: 150, 17: 150, 20: 65, 21: 65}  # fmt: skip


def test_feet_do_not_cross(mixed):
    # side by side (within 12 cm fore-aft), the left ball stays well left of the right one
    glob, pos = mixed["global"], mixed["pos"]
    fwd = glob[:, 0] @ np.array([0.0, 0.0, 1.0])  # SMPL +Z (forward) in the Z-up world
    fwd[:, 2] = 0.0
    fwd /= np.linalg.norm(fwd, axis=-1, keepdims=True)
    left = np.stack([-fwd[:, 1], fwd[:, 0], np.zeros(len(fwd))], -1)
    apart = pos[:, 10] - pos[:, 11]
    beside = np.abs(np.sum(apart * fwd, -1)) < 0.12
    assert beside.mean() > 0.1
    # 8 cm: feet never touch (planned steps keep 15 cm; pelvis yaw makes it look less)
    assert np.sum(apart * left, -1)[beside].min() > 0.08


def test_joint_limits(mixed):
    aa = mixed["poses"][:, :66].reshape(-1, 22, 3)  # as written: angle in [0, pi]
    deg = np.degrees(np.linalg.norm(aa, axis=-1))
    # knees: a hinge about the body's +X (flexion only), 0..150 deg
    knees = aa[:, [4, 5]]
    assert np.abs(knees[..., 1:]).max() < 1e-6
    assert knees[..., 0].min() >= -1e-9 and np.degrees(knees[..., 0].max()) <= 150.0
    # elbows: hinges about -Y (left) / +Y (right), flexion only, 0..150 deg
    assert np.abs(aa[:, [18, 19]][..., [0, 2]]).max() < 1e-6
    left, right = -aa[:, 18, 1], aa[:, 19, 1]
    assert min(left.min(), right.min()) >= -1e-9
    assert np.degrees(max(left.max(), right.max())) <= 150.0
    for j, limit in LIMITS.items():
        assert deg[:, j].max() <= limit, (j, deg[:, j].max())


def steady(labels, act, margin):
    """Frames labelled act that are at least `margin` frames inside such a run."""
    inside = labels == act
    ok = inside.copy()
    for k in range(1, margin + 1):
        ok[k:] &= inside[:-k]
        ok[:-k] &= inside[k:]
    return ok


def test_walking_and_running_speeds():
    config = synthetic.SyntheticConfig(
        min_seconds=8.0, max_seconds=8.0, activity_weights=(("walk", 1.0), ("run", 1.0))
    )
    speeds = {"walk": [], "run": []}
    for seed in range(4):
        seq = synthetic.generate_sequence(seed, config)
        # speed over 0.5 s (about a stride): the gait's own bob and sway averaged out
        disp = seq["trans"][30:, :2] - seq["trans"][:-30, :2]
        v = np.linalg.norm(disp, axis=-1) / 0.5
        labels = seq["activity"]
        for name, found in speeds.items():
            ok = steady(labels, ACT[name], 40)[15:-15]  # the window's centre is steady
            found.append(v[ok])
    walk, run = (np.concatenate(speeds[k]) for k in ("walk", "run"))
    assert len(walk) > 100 and len(run) > 100
    assert 0.5 <= walk.min() and walk.max() <= 2.0  # m/s, path curvature makes it a bit slower
    assert 2.0 <= run.min() and run.max() <= 4.0
    assert np.median(run) > np.median(walk) + 1.0


def test_head_height_standing_and_crouching():
    standing = synthetic.SyntheticConfig(
        min_seconds=4.0, max_seconds=4.0, activity_weights=(("idle", 1.0), ("wave", 1.0))
    )
    crouching = synthetic.SyntheticConfig(
        min_seconds=6.0, max_seconds=6.0, activity_weights=(("crouch", 1.0), ("pick_up", 1.0))
    )
    stand = concat([synthetic.generate_sequence(s, standing) for s in range(3)])
    crouch = concat([synthetic.generate_sequence(s, crouching) for s in range(3)])
    _, _, pos_s = kinematics(stand)
    _, _, pos_c = kinematics(crouch)
    head_s, head_c = pos_s[:, 15, 2], pos_c[:, 15, 2]
    assert 1.4 <= head_s.min() and head_s.max() <= 1.8  # the rest skeleton's head: 1.57 m
    assert head_c.max() <= 1.8
    for s, e in zip(crouch["start"][:-1], crouch["start"][1:]):
        assert head_c[s:e].min() < 1.35  # every crouch / pick-up gets at least 22 cm lower
    assert head_c.min() > 0.6  # squatting, not lying down


def tracker_state(seq):
    _, glob, pos = kinematics(seq)
    return glob[:, [15, 20, 21]], pos[:, [15, 20, 21]], pos


def test_legs_not_a_function_of_current_trackers():
    """Hidden per-sequence factors move the legs and leave the head and hands as they are:
    the same seed with another toe-out, swing clearance and step trigger (and stance width)
    gives near-identical trackers (relative to the root too) but other leg poses. The
    training data draws these factors per sequence (with the arm-to-leg phase offset and
    arm-swing gain, the crouch style ...), so equal tracker frames come with different legs:
    the lower body has to be read from the motion over time, not from one frame."""
    config = synthetic.SyntheticConfig(
        min_seconds=4.0, max_seconds=4.0, activity_weights=(("walk", 1.0), ("idle", 0.3))
    )
    change = {"toe_out": 0.35, "clearance": 0.1, "kick": 0.2, "step_thr": 0.16, "width": 1.2}
    legs = [1, 2, 4, 5, 7, 8]
    # two seeds that walk most of the time (an idle sequence has few steps to differ in)
    walking = [s for s in range(8) if (synthetic._generate(s, config)["activity"] == 1).mean() > 0.6]
    assert len(walking) >= 2, walking
    for seed in walking[:2]:
        a = synthetic._generate(seed, config)
        b = synthetic._generate(seed, config, style_overrides=change)
        glob_a, glob_b = kinematics(a)[1], kinematics(b)[1]
        rot_a, pos_a, all_a = tracker_state(a)
        rot_b, pos_b, all_b = tracker_state(b)
        # trackers: within 1.5 cm (the pelvis height follows the planted legs a little)
        assert np.abs(pos_a - pos_b).max() < 0.015
        assert angle_deg(rot_a, rot_b).max() < 0.5
        rel_a, rel_b = pos_a - all_a[:, :1], pos_b - all_b[:, :1]  # relative to the root
        assert np.abs(rel_a - rel_b).max() < 0.015
        # legs: clearly different (leg joint orientations, ankle placement)
        legs_deg = angle_deg(glob_a[:, legs], glob_b[:, legs]).max()
        ankles = np.linalg.norm(all_a[:, [7, 8]] - all_b[:, [7, 8]], axis=-1).max()
        assert legs_deg > 10.0 and ankles > 0.03, (legs_deg, ankles)


def angle_deg(r1, r2):
    """(..., 3, 3) x2 -> (...) degrees between the rotations."""
    cos = (np.einsum("...ji,...ji->...", r1, r2) - 1.0) / 2.0  # (trace(R1^T R2) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def test_config_validation():
    with pytest.raises(ValueError, match="min_seconds"):
        synthetic.SyntheticConfig(min_seconds=5.0, max_seconds=4.0)
    with pytest.raises(ValueError, match="unknown activity 'swim'"):
        synthetic.SyntheticConfig(activity_weights=(("swim", 1.0),))
    with pytest.raises(ValueError, match="all weights are zero"):
        synthetic.SyntheticConfig(activity_weights=(("walk", 0.0),))
    with pytest.raises(ValueError, match="run_speed"):
        synthetic.SyntheticConfig(run_speed=(1.0, 2.0))
    with pytest.raises(ValueError, match="seed"):
        synthetic.generate_sequence(-1, SHORT)
    with pytest.raises(ValueError, match="num_train"):
        synthetic.write_synthetic_set("/nonexistent", num_train=-1, num_test=1)


def test_single_activity_configs_generate():
    # every activity alone (jumps without a run-up, crouches, ...) gives a valid sequence
    for name in synthetic.ACTIVITIES:
        cfg = synthetic.SyntheticConfig(
            min_seconds=2.0, max_seconds=2.0, activity_weights=((name, 1.0),)
        )
        seq = synthetic.generate_sequence(5, cfg)
        assert np.isfinite(seq["poses"]).all()
        # those that start from a quiet stance get a calm idle first (about 1 s of the 2)
        least = 0.3 if ACT[name] in synth_plan.STILL_START else 0.5
        assert (seq["activity"] == ACT[name]).mean() > least or name == "jump"


def test_write_set_layout_and_loader(tmp_path):
    root = synthetic.write_synthetic_set(
        tmp_path / "set", num_train=2, num_test=1, seed=4, config=SHORT, workers=1
    )
    assert root == tmp_path / "set"
    train = read_split_file(root / "splits" / "train_split.txt")
    test = read_split_file(root / "splits" / "test_split.txt")
    assert train == ["SYNTH/train/seq_0000_poses.npz", "SYNTH/train/seq_0001_poses.npz"]
    assert test == ["SYNTH/test/seq_0000_poses.npz"]
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["generator_version"] == synthetic.GENERATOR_VERSION
    assert (manifest["num_train"], manifest["num_test"], manifest["seed"]) == (2, 1, 4)
    frames = 0
    for i, rel in enumerate(train):
        seq = load_amass_sequence(root / rel)  # the AMASS reader takes it as it is
        want = synthetic.generate_sequence(synthetic.sequence_seed(4, "train", i), SHORT)
        np.testing.assert_array_equal(seq.poses, want["poses"])
        np.testing.assert_array_equal(seq.trans, want["trans"])
        assert seq.gender == "male" and seq.source_fps == 60.0
        frames += seq.num_frames
    assert manifest["frames"]["train"] == frames
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]  # no temporary leftovers


def test_write_is_atomic(tmp_path, monkeypatch):
    calls = []
    real = synthetic._write_one

    def failing(job):
        calls.append(job)
        if len(calls) == 2:
            raise KeyboardInterrupt  # as if the run were killed mid-way
        return real(job)

    monkeypatch.setattr(synthetic, "_write_one", failing)
    with pytest.raises(KeyboardInterrupt):
        synthetic.write_synthetic_set(
            tmp_path / "set", num_train=2, num_test=1, config=SHORT, workers=1
        )
    assert list(tmp_path.iterdir()) == []  # nothing half written, nothing left behind


def test_write_refuses_to_replace_other_folders(tmp_path):
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="not a synthetic set"):
        synthetic.write_synthetic_set(other, num_train=1, num_test=0, config=SHORT, workers=1)
    assert (other / "notes.txt").read_text() == "keep me"


def test_parallel_workers_write_the_same_set(tmp_path):
    one = synthetic.write_synthetic_set(
        tmp_path / "one", num_train=3, num_test=1, config=SHORT, workers=1
    )
    two = synthetic.write_synthetic_set(
        tmp_path / "two", num_train=3, num_test=1, config=SHORT, workers=2
    )
    for rel in read_split_file(one / "splits" / "train_split.txt"):
        a, b = np.load(one / rel), np.load(two / rel)
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key])


def test_ensure_default_set_generates_once(tmp_path, monkeypatch):
    monkeypatch.setenv("BODIFF_CACHE", str(tmp_path / "cache"))
    root = synthetic.default_synthetic_root()
    assert root == tmp_path / "cache" / f"synthetic_v{synthetic.GENERATOR_VERSION}"
    got = synthetic.ensure_default_set(2, 1, config=SHORT, workers=1, progress=False)
    assert got == root and (root / "manifest.json").is_file()
    stamp = os.stat(root / "manifest.json").st_mtime_ns

    def no_work(*args, **kwargs):
        raise AssertionError("generated again")

    with monkeypatch.context() as m:
        m.setattr(synthetic, "write_synthetic_set", no_work)
        assert synthetic.ensure_default_set(2, 1, config=SHORT, progress=False) == root
    assert os.stat(root / "manifest.json").st_mtime_ns == stamp
    # a different request (counts, config) replaces the set
    other = dataclasses.replace(SHORT, max_seconds=2.5)
    synthetic.ensure_default_set(1, 1, config=other, workers=1, progress=False)
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["num_train"] == 1 and manifest["config"]["max_seconds"] == 2.5
    assert len(read_split_file(root / "splits" / "train_split.txt")) == 1
    assert not (root / "SYNTH" / "train" / "seq_0001_poses.npz").exists()
    # a set made by another generator version or other code is never reused
    manifest["code_digest"] = "0" * 16
    (root / "manifest.json").write_text(json.dumps(manifest))
    with monkeypatch.context() as m:
        m.setattr(synthetic, "write_synthetic_set", no_work)
        with pytest.raises(AssertionError, match="generated again"):
            synthetic.ensure_default_set(1, 1, config=other, progress=False)


# ----------------------------------------------------------------------------- VR families


@pytest.fixture(scope="module")
def families():
    """Three 8 s sequences of each VR family (with some idle between), with their FK."""
    out = {}
    for name in ("turn", "sit_stand", "kneel", "lunge", "gesture"):
        config = synthetic.SyntheticConfig(
            min_seconds=8.0, max_seconds=8.0, activity_weights=((name, 1.0), ("idle", 0.3))
        )
        data = concat([synthetic.generate_sequence(seed, config) for seed in range(3)])
        data["local"], data["global"], data["pos"] = kinematics(data)
        out[name] = data
    return out


FAMILIES = ("turn", "sit_stand", "kneel", "lunge", "gesture")


@pytest.mark.parametrize("name", FAMILIES)
def test_vr_families_physical(families, name):
    data = families[name]
    assert (data["activity"] == ACT[name]).mean() > 0.5
    pos, contact = data["pos"], data["foot_contact"]
    z = pos[..., 2]
    assert z.min() > -1e-6  # nothing below the floor
    np.testing.assert_allclose(z[:, [10, 11]][contact], 0.0, atol=1e-9)  # planted: on it
    assert z[:, [4, 5]].min() > synthetic.KNEE_FLOOR - 1e-3  # knees rest on it at most
    step, keep = per_seq_diff(data, pos[:, [10, 11], :2])
    planted = (contact[1:] & contact[:-1])[keep]
    assert np.linalg.norm(step, axis=-1)[planted].max() < 1e-6  # planted feet do not slide
    deg = np.degrees(np.linalg.norm(data["poses"][:, :66].reshape(-1, 22, 3), axis=-1))
    for j, limit in LIMITS.items():
        assert deg[:, j].max() <= limit, (name, j, deg[:, j].max())
    bones = np.linalg.norm(pos[:, 1:] - pos[:, list(SMPL_PARENTS[1:])], axis=-1)
    np.testing.assert_allclose(bones, np.broadcast_to(
        np.linalg.norm(default_rest_offsets()[1:], axis=-1), bones.shape), atol=1e-9)


def test_vr_families_do_what_they_say(families):
    starts = lambda d: zip(d["start"][:-1], d["start"][1:])
    # sitting: the pelvis comes down to a seat (0.45-0.65 m) with both feet planted
    d = families["sit_stand"]
    for s, e in starts(d):
        low = d["pos"][s:e, 0, 2].argmin() + s
        assert 0.45 < d["pos"][low, 0, 2] < 0.65 and d["foot_contact"][low].all()
        assert d["pos"][s:e, 0, 2].max() > 0.85  # and stands up again
    # kneeling: one knee comes down to the floor (within 2 cm of its resting height)
    d = families["kneel"]
    knee_low = [d["pos"][s:e][:, [4, 5], 2].min() for s, e in starts(d)]
    assert sum(k < synthetic.KNEE_FLOOR + 0.02 for k in knee_low) >= 2, knee_low
    # lunges: the feet come at least 0.5 m apart and the pelvis sinks below 0.85 m
    d = families["lunge"]
    apart = np.linalg.norm(d["pos"][:, 10, :2] - d["pos"][:, 11, :2], axis=-1)
    assert sum(apart[s:e].max() > 0.5 and d["pos"][s:e, 0, 2].min() < 0.85
               for s, e in starts(d)) >= 2
    # turning on the spot: the heading turns by > 1 rad, the pelvis stays within 0.5 m
    d = families["turn"]
    fwd = d["global"][:, 0] @ np.array([0.0, 0.0, 1.0])
    yaw = np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))
    for s, e in starts(d):
        assert np.ptp(yaw[s:e]) > 1.0
        assert np.ptp(d["pos"][s:e, 0, :2], axis=0).max() < 0.5
    # gestures: a hand rises to chest height (> 1.0 m) in front of the body
    d = families["gesture"]
    assert max(d["pos"][s:e][:, [20, 21], 2].max() for s, e in starts(d)) > 1.0


def test_family_recorded():
    seq = synthetic.generate_sequence(1, synthetic.SyntheticConfig(
        min_seconds=6.0, max_seconds=6.0, activity_weights=(("kneel", 1.0), ("idle", 0.2))))
    assert str(seq["family"]) == "kneel"
    assert synthetic.sequence_family(np.zeros(5, np.int8)) == "idle"


# ----------------------------------------------------------------------------- held-out family


def test_heldout_family_set(tmp_path):
    config = synthetic.SyntheticConfig(min_seconds=3.0, max_seconds=4.0)
    root = synthetic.write_synthetic_set(
        tmp_path / "set", num_train=4, num_test=2, num_heldout=3, seed=1, config=config,
        workers=1, heldout="sit_stand",
    )  # fmt: skip
    lists = {s: read_split_file(root / "splits" / f"{s}_split.txt")
             for s in ("train", "test", "heldout")}
    assert [len(v) for v in lists.values()] == [4, 2, 3]
    sit = ACT["sit_stand"]
    for split, rels in lists.items():
        for rel in rels:
            seq = load_amass_sequence(root / rel)  # an AMASS reader still reads it
            act = np.load(root / rel)["activity"]
            if split == "heldout":
                assert (act == sit).mean() > 0.3 and str(np.load(root / rel)["family"]) == "sit_stand"
            else:  # not one frame of the family in train or test
                assert not (act == sit).any(), (split, rel)
            assert seq.poses.shape[0] == act.shape[0]
    manifest = synthetic.read_manifest(root)
    assert manifest["heldout"] == "sit_stand" and manifest["num_heldout"] == 3
    assert manifest["families"]["heldout"] == ["sit_stand"] * 3
    assert "sit_stand" not in manifest["activity_frames"]["train"]
    assert synthetic.split_configs(config, None)["train"] is config  # no family: as before
    with pytest.raises(ValueError, match="heldout family 'gesture'"):
        synthetic.write_synthetic_set(tmp_path / "x", num_train=1, num_test=1, heldout="gesture")
    assert synthetic.default_synthetic_root("kneel").name.endswith("_heldout_kneel")


def test_prepare_heldout_default(tmp_path):
    from bodiff_jax.data.heldout import prepare_heldout_default
    from bodiff_jax.data.splits import open_split

    config = synthetic.SyntheticConfig(min_seconds=2.0, max_seconds=2.5)
    out = prepare_heldout_default(
        "kneel", num_train=2, num_test=1, num_heldout=2, config=config, root=tmp_path / "raw",
        out_dir=tmp_path / "prep", progress=False,
    )  # fmt: skip
    assert [len(open_split(out, s)) for s in ("train", "test", "heldout")] == [2, 1, 2]
    assert open_split(out, "heldout").sparse.shape[1] == 54
