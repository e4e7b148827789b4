"""Frechet distance against closed forms and scipy; the feature extractor trains and round-trips."""

import json
import os

import jax
import numpy as np
import pytest
import scipy.linalg

from bodiff_jax.evaluation import fid as F


def random_spd(d, rng, rank=None):
    a = rng.normal(size=(d, rank or d))
    return a @ a.T / d + (0 if rank else 0.1 * np.eye(d))


def test_frechet_of_shifted_identity_gaussians_is_the_squared_shift():
    d = np.array([1.0, -2.0, 0.5, 0.0])
    value = F.frechet_distance(np.zeros(4), np.eye(4), d, np.eye(4))
    assert value == pytest.approx(float(d @ d), abs=1e-12)  # tr terms cancel exactly: 4+4-2*4


def test_frechet_of_diagonal_gaussians_by_hand():
    a, b = np.array([1.0, 4.0, 9.0]), np.array([4.0, 1.0, 0.25])
    expected = np.sum((np.sqrt(a) - np.sqrt(b)) ** 2)  # commuting case: |sqrt(S1)-sqrt(S2)|_F^2
    value = F.frechet_distance(np.zeros(3), np.diag(a), np.zeros(3), np.diag(b))
    assert value == pytest.approx(expected, abs=1e-12)  # float64 eigh round-off


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_frechet_matches_scipy_sqrtm(seed):
    rng = np.random.default_rng(seed)
    dim = 6
    mu1, mu2 = rng.normal(size=dim), rng.normal(size=dim)
    s1, s2 = random_spd(dim, rng), random_spd(dim, rng)
    covmean = scipy.linalg.sqrtm(s1 @ s2).real
    expected = np.sum((mu1 - mu2) ** 2) + np.trace(s1) + np.trace(s2) - 2 * np.trace(covmean)
    # two different O(d^3) float64 algorithms on well-conditioned 6x6 matrices: ~1e-13
    assert F.frechet_distance(mu1, s1, mu2, s2) == pytest.approx(expected, rel=1e-9, abs=1e-10)


def test_frechet_with_singular_covariances_is_finite():
    rng = np.random.default_rng(3)
    s1, s2 = random_spd(5, rng, rank=2), random_spd(5, rng, rank=3)
    value = F.frechet_distance(np.zeros(5), s1, np.ones(5), s2)
    # the covariance part is a squared Bures distance (>= 0), so the value is at least the
    # mean term |1|^2 * 5; 1e-9 absorbs eigenvalue round-off of the clipped zero modes
    assert np.isfinite(value) and value >= 5.0 - 1e-9


def test_fid_from_features():
    rng = np.random.default_rng(4)
    f = rng.normal(size=(200, 8))
    # identical sets: the two Gaussians coincide; eigen round-off ~1e-13
    assert F.fid_from_features(f, f) == pytest.approx(0.0, abs=1e-9)
    # a pure shift of the same samples: covariances identical, so exactly |shift|^2
    shift = np.arange(8) / 4.0
    assert F.fid_from_features(f, f + shift) == pytest.approx(float(shift @ shift), rel=1e-9)
    with pytest.raises(ValueError, match="feature sizes"):
        F.fid_from_features(f, f[:, :7])
    with pytest.raises(ValueError, match="N >= 2"):
        F.fid_from_features(f[:1], f)


def test_frechet_validation():
    with pytest.raises(ValueError, match="covariances"):
        F.frechet_distance(np.zeros(3), np.eye(2), np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="NaN"):
        F.frechet_distance(np.zeros(2), np.full((2, 2), np.nan), np.zeros(2), np.eye(2))


def motion_windows(n, w=9, seed=0, noise=0.0):
    """(N, W, 22, 3): one body swaying along fixed per-joint directions, with a random
    amplitude, frequency and phase per window and a random world placement (metres): few
    factors of variation, so a small autoencoder can learn them."""
    rng = np.random.default_rng(seed)
    fixed = np.random.default_rng(1234)  # the same body and sway directions in every set
    body = fixed.normal(scale=0.3, size=(1, 1, 22, 3))
    direction = fixed.normal(size=(1, 1, 22, 3))
    t = np.arange(w)[None, :, None, None] / 60.0
    amp = rng.uniform(0.02, 0.1, size=(n, 1, 1, 1))
    freq = rng.uniform(0.5, 3.0, size=(n, 1, 1, 1))
    phase = rng.uniform(0, 2 * np.pi, size=(n, 1, 1, 1))
    place = rng.normal(scale=2.0, size=(n, 1, 1, 3))
    x = place + body + amp * direction * np.sin(2 * np.pi * freq * t + phase)
    return x + noise * rng.normal(size=x.shape)


TINY = F.ExtractorConfig(window=9, hidden=16, latent=8, kernel=3, num_layers=1)


@pytest.fixture(scope="module")
def trained():
    windows = motion_windows(96, seed=0)
    params, losses = F.train_extractor(
        jax.random.key(0), windows, 60, config=TINY, batch_size=32, learning_rate=3e-3
    )
    return params, losses


def test_extractor_trains_and_loss_decreases(trained):
    _, losses = trained
    assert losses.shape == (60,) and np.all(np.isfinite(losses))
    # standardised targets start near MSE 1; on these few-factor windows 60 Adam steps at
    # 3e-3 bring it to ~0.45 (measured), so 0.7x leaves room for platform differences
    assert losses[-10:].mean() < 0.7 * losses[:5].mean()


def test_extract_shapes_and_fid_behaviour(trained):
    params, _ = trained
    real_a = motion_windows(64, seed=1)
    real_b = motion_windows(64, seed=2)
    feats = F.extract(params, real_a, batch_size=40)  # uneven batches are padded
    assert feats.shape == (64, 8) and feats.dtype == np.float64
    np.testing.assert_allclose(F.extract(params, real_a[:5]), feats[:5], rtol=1e-5, atol=1e-5)
    # (padding must not change a window's features: same float32 computation per row)
    assert F.compute_fid(params, real_a, real_a) == pytest.approx(0.0, abs=1e-6)
    # windows are placed relative to their first-frame pelvis: a world shift changes nothing
    shifted = real_a + np.array([5.0, -3.0, 1.0])
    np.testing.assert_allclose(F.extract(params, shifted), feats, atol=1e-3)  # float32 of ~5 m
    jittery = motion_windows(64, seed=2, noise=0.05)
    assert F.compute_fid(params, real_a, jittery) > F.compute_fid(params, real_a, real_b)
    with pytest.raises(ValueError, match="window 9"):
        F.extract(params, motion_windows(4, w=11))


def test_save_load_round_trip(trained, tmp_path):
    params, _ = trained
    path = F.save_extractor(tmp_path / "fid_extractor.npz", params, TINY, metadata={"steps": 60})
    assert sorted(os.listdir(tmp_path)) == ["fid_extractor.json", "fid_extractor.npz"]
    info = json.loads((tmp_path / "fid_extractor.json").read_text())
    assert info["name"] == F.FID_NAME == "FID (bodiff extractor)"
    assert info["config"]["window"] == 9 and info["metadata"] == {"steps": 60}
    loaded, config = F.load_extractor(path)
    assert config == TINY
    w = motion_windows(10, seed=5)
    np.testing.assert_array_equal(F.extract(loaded, w), F.extract(params, w))  # same bits
    with pytest.raises(ValueError, match=".npz"):
        F.save_extractor(tmp_path / "x.bin", params, TINY)
    with pytest.raises(FileNotFoundError):
        F.load_extractor(tmp_path / "missing.npz")


def test_rotation_windows():
    # 6D windows take the same path minus the pelvis placement; init + extract only (a second
    # training run would cost a second multi-second compile for the same code)
    rng = np.random.default_rng(6)
    windows = rng.normal(size=(16, 5, 22, 6))
    cfg = F.ExtractorConfig(window=5, feats=6, hidden=8, latent=4, kernel=3, num_layers=1)
    params = F.init_extractor(jax.random.key(1), cfg)
    assert F.config_from_params(params) == cfg
    feats = F.extract(params, windows)
    assert feats.shape == (16, 4) and np.all(np.isfinite(feats))
    # no pelvis placement for rotations: a constant offset changes the features
    assert not np.allclose(F.extract(params, windows + 1.0), feats)
    with pytest.raises(ValueError, match="6D rotations"):
        F.extract(params, windows[..., :3])


def test_windows_from_sequences():
    seqs = [np.zeros((10, 22, 3)), np.zeros((3, 22, 3)), np.ones((7, 22, 3))]
    w = F.windows_from_sequences(seqs, window=5, stride=2)
    # starts 0, 2, 4 in the first (10 frames), none in the second, 0, 2 in the third
    assert w.shape == (5, 5, 22, 3)
    assert w[:3].sum() == 0 and np.all(w[3:] == 1)
    with pytest.raises(ValueError, match="at least 50 frames"):
        F.windows_from_sequences(seqs, window=50, stride=1)
