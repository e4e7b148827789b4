"""Training-time augmentation wired into training (DataConfig.augment -> train.train_sampler):
off gives the windows the training loop drew before it existed, on gives other windows whose
sparse signal is the FK of their own targets, the same (seed, step) gives the same batch, a
run with augmentation trains and resumes bitwise, and the command line sets it."""

from __future__ import annotations

import dataclasses
import json

import chex
import jax
import numpy as np
import pytest

from bodiff_jax import config as config_lib
from bodiff_jax.geometry import kinematics, rotations, tracking
from bodiff_jax.training import train
from bodiff_jax.commands import train as train_cmd
from bodiff_jax.config import DataConfig, ExperimentConfig, TrainConfig
from bodiff_jax.configs import recipes
from bodiff_jax.data.augment import AugmentConfig
from bodiff_jax.data.windows import Prefetcher, WindowSampler
from bodiff_jax.models import DiTConfig
from bodiff_jax.geometry.skeleton import default_rest_offsets

W = 41
F32 = 2e-5  # float32 storage of the prepared arrays
NOISE_FREE = AugmentConfig(yaw=True, mirror_prob=0.5, stretch=(0.8, 1.25))


@pytest.fixture(scope="module")
def split(three_sequence_split):
    return three_sequence_split  # tests/conftest.py


def config(augment: AugmentConfig | None = None, **train_kw) -> ExperimentConfig:
    kw = {"lr": 1e-3, "lr_scale_by_devices": False, "batch_size": 4, "num_steps": 2,
          "log_every": 1, "eval_every": 0, "ckpt_every": 2, "keep_checkpoints": 2,
          "val_batches": 0, "progress_bar": False, "seed": 3}
    kw.update(train_kw)
    return ExperimentConfig(name="aug", model=DiTConfig(width=32, depth=1, heads=2, window=W,
                                                        learn_sigma=False),
                            diffusion=recipes.diffusion_config(),
                            data=DataConfig(window=W, augment=augment or AugmentConfig()),
                            train=TrainConfig(**kw))


def jax_fk_sparse(x0, trans):
    """The project's own FK + sparse signal (float64) of windows x0 (B, W, 22, 6), trans."""
    with jax.enable_x64(True):
        local = rotations.sixd_to_matrix(np.asarray(x0, np.float64))
        glob, pos = kinematics.forward_kinematics(
            local, default_rest_offsets(), root_translation=np.asarray(trans, np.float64))
        return np.asarray(tracking.sparse_signal(glob, pos))


def test_off_gives_the_batches_of_the_pipeline_before_augmentation(split):
    # one process: the training loop at main built WindowSampler(split, window, batch, seed)
    before = WindowSampler(split, window=W, batch_size=8, seed=3)
    now = train.train_sampler(config(), split, 8)
    assert now.augment is None
    for k in (0, 1, 17):
        for a, b in zip(now.batch(k), before.batch(k), strict=True):
            np.testing.assert_array_equal(a, b)
    # two processes: each takes its half of the one-process global batch of 16
    whole = WindowSampler(split, window=W, batch_size=16, seed=3)
    for process in (0, 1):
        share = train.train_sampler(config(), split, 8, process, 2)
        for k in (0, 17):
            for a, b in zip(share.batch(k), whole.batch(k), strict=True):
                np.testing.assert_array_equal(a, b[8 * process: 8 * process + 8])
    # and the default DataConfig has augmentation off
    assert not DataConfig().augment.active


def test_on_batches_differ_and_their_sparse_signal_is_the_fk_of_their_targets(split):
    plain = train.train_sampler(config(), split, 8)
    aug = train.train_sampler(config(NOISE_FREE), split, 8)
    x0, sparse = aug.batch(0)
    assert x0.shape == (8, W, 22, 6) and sparse.shape == (8, W, 54)
    assert x0.dtype == sparse.dtype == np.float32
    assert not np.allclose(x0, plain.batch(0)[0], atol=1e-3)
    # the same windows with their root translation (the augmentation's random numbers do not
    # depend on the fields asked for)
    twin = WindowSampler(split, window=W, batch_size=8, seed=3, augment=NOISE_FREE,
                         fields=("x0", "sparse", "trans"))
    tx0, tsparse, trans = twin.batch(0)
    np.testing.assert_array_equal(tx0, x0)
    np.testing.assert_array_equal(tsparse, sparse)
    # frame 0 of a window has no predecessor inside it: its velocities are not recomputable
    np.testing.assert_allclose(sparse[:, 1:], jax_fk_sparse(x0, trans), atol=5 * F32)
    # tracker noise changes the sparse signal only: the same targets, another condition
    noisy = train.train_sampler(config(dataclasses.replace(
        NOISE_FREE, pos_noise_m=0.01, rot_noise_deg=2.0, dropout_prob=0.5)), split, 8)
    nx0, nsparse = noisy.batch(0)
    np.testing.assert_array_equal(nx0, x0)
    assert np.abs(nsparse[..., 36:45] - sparse[..., 36:45]).max() > 0.005


def test_same_seed_and_step_give_the_same_batch(split):
    cfg = config(recipes.RECIPE_AUGMENT)
    a, b = train.train_sampler(cfg, split, 8), train.train_sampler(cfg, split, 8)
    for k in (0, 5):
        for x, y in zip(a.batch(k), b.batch(k), strict=True):
            np.testing.assert_array_equal(x, y)
    # a sampler restored at step 5 (a resumed run) draws batch 5 next
    b.restore({"seed": b.seed, "batch_index": 5})
    for x, y in zip(b.next(), a.batch(5), strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.batch(6)[1], a.batch(5)[1])  # another step, another batch
    other = train.train_sampler(dataclasses.replace(
        cfg, train=dataclasses.replace(cfg.train, seed=4)), split, 8)
    assert not np.array_equal(other.batch(5)[1], a.batch(5)[1])  # another seed too


def test_training_with_augmentation_runs_and_resumes_bitwise(tmp_path, split):
    splits = (split, None)
    aug = recipes.RECIPE_AUGMENT
    full = train.train_and_evaluate(config(aug, num_steps=3), tmp_path / "full", splits=splits)
    train.train_and_evaluate(config(aug, num_steps=2), tmp_path / "split", splits=splits)
    resumed = train.train_and_evaluate(config(aug, num_steps=3), tmp_path / "split",
                                       splits=splits)
    assert int(full.step) == int(resumed.step) == 3
    chex.assert_trees_all_equal(jax.device_get(full), jax.device_get(resumed))
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(full.params))
    saved = config_lib.from_dict(json.loads((tmp_path / "full" / "config.json").read_text()))
    assert saved.data.augment == aug
    # the compiled step does not depend on the augmentation (no recompilation for it)
    assert train._step_key(config(aug)) == train._step_key(config())


def test_command_line_sets_the_augmentation(capsys):
    cfg, _ = train_cmd.resolve_config(["--config", "tiny", "--data.augment.mirror-prob", "0.5",
                                       "--data.augment.stretch", "0.8,1.25",
                                       "--data.augment.yaw", "true",
                                       "--data.augment.pos-noise-m", "0.005",
                                       "--train.time-budget-s", "30"])
    assert cfg.data.augment == AugmentConfig(yaw=True, mirror_prob=0.5, stretch=(0.8, 1.25),
                                             pos_noise_m=0.005)
    assert cfg.train.time_budget_s == 30.0
    # the JSON round trip keeps it; a config.json written before the field loads with it off
    d = json.loads(json.dumps(config_lib.to_dict(cfg)))
    assert d["data"]["augment"]["stretch"] == [0.8, 1.25]
    assert config_lib.from_dict(d) == cfg
    del d["data"]["augment"]
    assert config_lib.from_dict(d).data.augment == AugmentConfig()
    with pytest.raises(ValueError, match="data.augment.bogus"):
        config_lib.apply_overrides(cfg, {"data.augment.bogus": 1})
    with pytest.raises(ValueError, match="data.augment.bogus"):
        config_lib.from_dict({**d, "data": {"augment": {"bogus": 1}}})
    # a bad value is one line and exit status 2
    assert train_cmd.main(["--config", "tiny", "--data.augment.mirror-prob", "1.5",
                           "--print-config"]) == 2
    err = capsys.readouterr().err
    assert "mirror_prob" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(SystemExit):
        train_cmd.main(["--config", "tiny", "--help"])
    assert "--data.augment.mirror-prob" in capsys.readouterr().out


def test_prefetcher_gives_the_samplers_batches_and_state(split):
    cfg = config(recipes.RECIPE_AUGMENT)
    ref, sampler = train.train_sampler(cfg, split, 4), train.train_sampler(cfg, split, 4)
    sampler.restore({"seed": sampler.seed, "batch_index": 2})
    pre = Prefetcher(sampler, depth=2)
    try:
        for k in (2, 3, 4):
            for x, y in zip(pre.next(), ref.batch(k), strict=True):
                np.testing.assert_array_equal(x, y)
            assert sampler.state() == {"seed": sampler.seed, "batch_index": k + 1}
        sampler.restore({"seed": sampler.seed, "batch_index": 1})  # moved back: redrawn
        for x, y in zip(pre.next(), ref.batch(1), strict=True):
            np.testing.assert_array_equal(x, y)
    finally:
        pre.close()
