"""AvatarPoser: variants and sizes, shapes, loss, learning, causality, whole sequences, IK, and
one step of the project's trainer.

Data: a few smooth synthetic motions built from real rotations (per-joint axis-angle sinusoids
-> FK with the default skeleton -> the 54-D sparse signal of docs/REFERENCE.md section 4), so the FK loss and
the IK see consistent rotations and positions.
"""

from __future__ import annotations

import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bodiff_jax import config as config_lib
from bodiff_jax.inference import sequence as inference
from bodiff_jax.geometry import kinematics, rotations, skeleton, tracking
from bodiff_jax.training import losses, train
from bodiff_jax import models
from bodiff_jax.config import DataConfig, ExperimentConfig, TrainConfig
from bodiff_jax.models import avatarposer as ap
from bodiff_jax.models.avatarposer import AvatarPoserConfig

W = 8  # a short window keeps every compile small
TINY = AvatarPoserConfig.tiny(window=W)
TINY_SEQ = AvatarPoserConfig.tiny(window=W, predict="sequence")
apply = jax.jit(ap.avatarposer_apply, static_argnums=1)  # one compile per config and shape
pose_terms = jax.jit(losses.pose_loss_terms)


@jax.jit
def _motion(aa, trans):
    rot = rotations.axis_angle_to_matrix(aa)  # (N, 22, 3, 3)
    glob, pos = kinematics.forward_kinematics(rot, skeleton.default_rest_offsets(),
                                              root_translation=trans)
    return rotations.matrix_to_sixd(rot[1:]), tracking.sparse_signal(glob, pos)


def synthetic_motion(frames: int, seed: int):
    """(x0 (frames, 22, 6), sparse (frames, 54)) float32 of one smooth random motion."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames + 1, dtype=np.float64)[:, None, None]  # one extra: sparse drops frame 0
    amp = rng.uniform(0.1, 0.6, (1, 22, 3))
    aa = amp * np.sin(rng.uniform(0.03, 0.1, (1, 22, 3)) * t + rng.uniform(0, 6.3, (1, 22, 3)))
    trans = np.concatenate([0.01 * t[:, 0], np.full((frames + 1, 1), 0.9), 0.005 * t[:, 0]], -1)
    x0, sparse = _motion(jnp.asarray(aa, jnp.float32), jnp.asarray(trans, jnp.float32))
    return np.asarray(x0, np.float32), np.asarray(sparse, np.float32)


class MemorySplit:
    """A PreparedSplit stand-in: sequences of synthetic_motion concatenated."""

    def __init__(self, num_seq: int = 3, frames: int = 48, seed: int = 0):
        parts = [synthetic_motion(frames, seed + i) for i in range(num_seq)]
        self.x0 = np.concatenate([p[0] for p in parts])
        self.sparse = np.concatenate([p[1] for p in parts])
        self.offsets = np.arange(0, num_seq * frames + 1, frames, dtype=np.int64)
        self.names = [f"seq{i}" for i in range(num_seq)]


@pytest.fixture(scope="module")
def split():
    return MemorySplit()


@pytest.fixture(scope="module")
def params():
    return models.init_params(jax.random.key(0), TINY)


def windows(split, starts):
    rows = np.asarray(starts)[:, None] + np.arange(W)
    return {"x0": jnp.asarray(split.x0[rows]), "sparse": jnp.asarray(split.sparse[rows])}


# --------------------------------------------------------------------------- variants, shapes
def test_param_counts_of_every_variant():
    # exact figures: embed 54*256+256, per layer 4*(256^2+256) + 2*256*2048+2048+256 + 4*256,
    # heads (256*256+256) + (256*6+6) and (256*256+256) + (256*126+126)
    single = ap.num_params(AvatarPoserConfig.single_frame())
    assert single == 4_124_804
    assert 3.9e6 < single < 4.3e6  # the paper's "4 M"
    assert ap.num_params(AvatarPoserConfig.sequence()) == single  # same network
    large = ap.num_params(AvatarPoserConfig.large())
    assert large == 22_391_428
    assert 21e6 < large < 23e6  # the paper's "22 M"
    assert AvatarPoserConfig.sequence().predict == "sequence"
    assert AvatarPoserConfig.single_frame().orient_weight == 0.02


def test_init_matches_shapes_and_registry(params):
    assert models.count_params(params) == ap.num_params(TINY)
    assert jax.tree.map(jnp.shape, params) == jax.tree.map(
        lambda s: s, ap.param_shapes(TINY), is_leaf=lambda x: isinstance(x, tuple))
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(params))
    with pytest.raises(ValueError, match="not a denoiser"):
        models.denoise(params, TINY, jnp.zeros((1, W, 22, 6)), jnp.zeros((1,), jnp.int32),
                       jnp.zeros((1, W, 54)))


def test_output_shapes(params, split):
    sparse = windows(split, [0, 5, 9])["sparse"]  # (3, W, 54)
    assert apply(params, TINY, sparse).shape == (3, 22, 6)
    assert apply(params, TINY_SEQ, sparse).shape == (3, W, 22, 6)
    # no positional encoding: any window length runs (the config's W is the training window)
    assert apply(params, TINY, sparse[:, :3]).shape == (3, 22, 6)


def test_last_is_the_last_token_of_sequence(params, split):
    sparse = windows(split, [2, 30])["sparse"]
    last = apply(params, TINY, sparse)
    seq = apply(params, TINY_SEQ, sparse)
    np.testing.assert_allclose(last, seq[:, -1], atol=1e-6)  # same computation, fp32 noise


def test_bad_inputs_raise(params):
    with pytest.raises(ValueError, match="sparse must have shape"):
        apply(params, TINY, jnp.zeros((2, W, 53)))
    with pytest.raises(ValueError, match="shape"):
        apply(params, AvatarPoserConfig.tiny(embed=64), jnp.zeros((2, W, 54)))
    with pytest.raises(ValueError, match="dropout"):
        AvatarPoserConfig(dropout=0.1)
    with pytest.raises(ValueError, match="divisible"):
        AvatarPoserConfig(embed=30, heads=8)
    with pytest.raises(ValueError, match="predict"):
        AvatarPoserConfig(predict="middle")


# --------------------------------------------------------------------------- loss
def test_pose_terms_zero_for_a_perfect_prediction(split):
    target = jnp.asarray(split.x0[:10])
    terms = pose_terms(target, target)
    for name, value in terms.items():
        assert float(value) == 0.0, name  # identical inputs give identical FK, exactly
    moved = target.at[:, 18].set(rotations.axis_angle_to_sixd(jnp.array([0.0, 0.0, 0.5])))
    terms = pose_terms(moved, target)
    assert float(terms["rot_l1"]) > 0 and float(terms["pos_l1_m"]) > 0
    assert float(terms["orient_l1"]) == 0.0  # the root was not touched


def test_sequence_loss_targets_every_frame(params, split):
    # predict="sequence" has the same parameters as "last": only the read-out differs
    batch = windows(split, [0, 7])
    loss, aux = jax.jit(losses.avatarposer_loss, static_argnums=1)(params, TINY_SEQ, batch)
    pred = apply(params, TINY_SEQ, batch["sparse"])
    expect = pose_terms(pred, batch["x0"])
    np.testing.assert_allclose(aux["rot_l1"], expect["rot_l1"], rtol=1e-6)  # same arithmetic
    assert np.isfinite(float(loss))


# --------------------------------------------------------------------------- whole sequences
def test_last_sequence_is_causal(params, split):
    sparse = jnp.asarray(split.sparse[:30])
    out = inference.regress_sequence(params, TINY, sparse, chunk=7)  # chunking: 30 = 4*7 + 2
    assert out.shape == (30, 22, 6)
    traced = jax.jit(lambda p, s: inference.regress_sequence(p, TINY, s, chunk=7))(params, sparse)
    np.testing.assert_allclose(traced, out, atol=1e-5)  # the jit path: same windows
    t = 17
    future = sparse.at[t + 1:].add(5.0)
    out2 = inference.regress_sequence(params, TINY, future, chunk=7)
    np.testing.assert_array_equal(out[: t + 1], out2[: t + 1])  # no path from the future
    assert not np.allclose(out[t + 1:], out2[t + 1:])
    # frame t is the last token of the window t-W+1..t; early frames repeat frame 0
    np.testing.assert_allclose(
        out[t], apply(params, TINY, sparse[None, t - W + 1: t + 1])[0], atol=1e-5)
    early = jnp.concatenate([jnp.repeat(sparse[:1], W - 3, 0), sparse[:3]])[None]
    np.testing.assert_allclose(out[2], apply(params, TINY, early)[0], atol=1e-5)
    # (atol: batched vs single-window matmuls differ in float32 rounding only)


@pytest.mark.parametrize("frames", [3, 16, 21])
def test_sequence_mode_covers_every_frame(params, split, frames):
    sparse = jnp.asarray(split.sparse[:frames])
    out = inference.regress_sequence(params, TINY_SEQ, sparse)
    assert out.shape == (frames, 22, 6)
    if frames < W:  # one window, padded at the front with frame 0
        padded = jnp.concatenate([jnp.repeat(sparse[:1], W - frames, 0), sparse])[None]
        expect = apply(params, TINY_SEQ, padded)[0, W - frames:]
    else:  # windows [0, W), [W, 2W), ..., the last one ending at the final frame
        parts, start = [], 0
        while start < frames:
            s = min(start, frames - W)
            win = apply(params, TINY_SEQ, sparse[None, s: s + W])[0]
            parts.append(win[start - s:])
            start += W
        expect = jnp.concatenate(parts)
    np.testing.assert_allclose(out, expect, atol=1e-5)  # float32 batching rounding only


# --------------------------------------------------------------------------- IK
def test_ik_refine_pulls_the_wrists_to_the_trackers(split):
    sparse = jnp.asarray(split.sparse[:12])
    gt = jnp.asarray(split.x0[:12])
    rng = np.random.default_rng(3)
    noise = jnp.asarray(rng.normal(0.0, 0.15, (12, len(inference.ARM_JOINTS), 3)), jnp.float32)
    arm = np.asarray(inference.ARM_JOINTS)

    @jax.jit
    def perturb(local_6d, noise):  # arm joints rotated by ~0.15 rad about random axes
        rot = rotations.sixd_to_matrix(local_6d)
        return rotations.matrix_to_sixd(
            rot.at[:, arm].set(rot[:, arm] @ rotations.axis_angle_to_matrix(noise)))

    pred = perturb(gt, noise)

    @jax.jit
    def wrist_errors(local_6d):
        _, pos = kinematics.forward_kinematics(rotations.sixd_to_matrix(local_6d),
                                               skeleton.default_rest_offsets())
        pos = tracking.head_align(pos, sparse[:, 36:39])
        err = pos[:, list(skeleton.HAND_JOINTS)] - sparse[:, 39:45].reshape(-1, 2, 3)
        return jnp.mean(jnp.linalg.norm(err, axis=-1))

    def wrist_error(local_6d):
        return float(wrist_errors(local_6d))

    assert wrist_error(gt) < 1e-5  # the sparse signal was built from this pose (fp32)
    before = wrist_error(pred)
    refined = inference.ik_refine(pred, sparse)
    more = inference.ik_refine(pred, sparse, steps=40, lr=0.01)
    assert refined.shape == (12, 22, 6)
    assert wrist_error(refined) < 0.6 * before, (before, wrist_error(refined))
    assert wrist_error(more) < 0.2 * before, (before, wrist_error(more))
    others = [j for j in range(22) if j not in inference.ARM_JOINTS]
    # untouched up to the Gram-Schmidt round trip of the output (float32 rounding)
    np.testing.assert_allclose(refined[:, others], pred[:, others], atol=1e-6)
    # frames are independent: chunks of 5 (12 = 5 + 5 + 2, the last padded) give the same
    # result as one chunk of 16 (fp32 rounding of different batch shapes only)
    chex.assert_trees_all_close(inference.ik_refine(pred, sparse, chunk=5), refined, atol=1e-5)


# --------------------------------------------------------------------------- the trainer
def test_config_round_trip():
    cfg = ExperimentConfig(name="ap", model=AvatarPoserConfig.large(), data=DataConfig())
    assert config_lib.from_dict(json.loads(json.dumps(config_lib.to_dict(cfg)))) == cfg


def test_the_trainer_trains_it(split, tmp_path):
    """30 AdamW steps of bodiff_jax.training.train on random windows: AvatarPoser's loss
    (not the diffusion loss) is used, is finite, and falls; config.json round-trips."""
    cfg = ExperimentConfig(
        name="ap-tiny", model=TINY, data=DataConfig(window=W),
        train=TrainConfig(lr=3e-3, lr_scale_by_devices=False, batch_size=16, num_steps=30,
                          log_every=10, eval_every=0, ckpt_every=0, progress_bar=False))
    assert not models.is_denoiser(cfg.model)
    state = train.train_and_evaluate(cfg, tmp_path, splits=(split, None))
    assert int(state.step) == 30
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [10, 20, 30]
    assert {"loss", "orient_l1", "rot_l1", "pos_l1_m", "mpjpe_rootrel_cm"} <= set(records[-1])
    losses = [r["loss"] for r in records]  # each the mean over 10 steps
    assert np.all(np.isfinite(losses))
    # from a random init the L1 loss roughly halves within 30 steps at lr 3e-3; 0.8 leaves
    # room for batch-to-batch noise of the random windows
    assert losses[-1] < 0.8 * losses[0], losses
    saved = config_lib.from_dict(json.loads((tmp_path / "config.json").read_text()))
    assert saved.model == TINY
