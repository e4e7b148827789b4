"""The temporal filter of rotations (bodiff_jax.inference.smoothing) and where it is applied."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bodiff_jax.geometry import kinematics, rotations, skeleton, tracking
from bodiff_jax.evaluation import metrics
from bodiff_jax import models
from bodiff_jax.inference import smoothing
from bodiff_jax.configs import get_config
from bodiff_jax.inference.sequence import predict_sequence
from bodiff_jax.inference.smoothing import gaussian_kernel, smooth_rotations


def _random_motion(key, t=90, j=22):
    """A smooth random rotation track (T, J, 6) plus per-frame noise of ~2 degrees."""
    k1, k2 = jax.random.split(key)
    freq = jnp.linspace(0.5, 2.0, j)[:, None]
    phase = jax.random.uniform(k1, (j, 3)) * 6.28
    time = jnp.arange(t)[:, None, None] / 60.0
    aa = 0.6 * jnp.sin(2 * jnp.pi * freq[None] * time + phase[None])  # (T, J, 3)
    clean = rotations.matrix_to_sixd(rotations.axis_angle_to_matrix(aa))
    noise = 0.035 * jax.random.normal(k2, aa.shape)
    noisy = rotations.matrix_to_sixd(rotations.axis_angle_to_matrix(aa + noise))
    return clean, noisy


def test_kernel_is_normalized_gaussian():
    taps = gaussian_kernel(1.0)
    assert taps.size == 7 and np.isclose(taps.sum(), 1.0)
    # the definition: exp(-x^2 / 2 sigma^2), normalized; symmetric, peak at the centre
    want = np.exp(-0.5 * np.arange(-3, 4) ** 2)
    np.testing.assert_allclose(taps, want / want.sum(), rtol=1e-12)
    assert gaussian_kernel(0).tolist() == [1.0]
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="sigma"):
            gaussian_kernel(bad)


def test_output_is_rotations_and_constant_track_is_fixed():
    _, noisy = _random_motion(jax.random.key(0))
    out = smooth_rotations(noisy, 1.5)
    assert out.shape == noisy.shape
    R = rotations.sixd_to_matrix(out)
    eye = jnp.broadcast_to(jnp.eye(3), R.shape)
    np.testing.assert_allclose(R @ jnp.swapaxes(R, -1, -2), eye, atol=1e-5)
    np.testing.assert_allclose(jnp.linalg.det(R), 1.0, atol=1e-5)
    still = jnp.broadcast_to(noisy[:1], noisy.shape)  # a pose held still is left as it is
    np.testing.assert_allclose(smooth_rotations(still, 2.0), still, atol=1e-6)
    np.testing.assert_array_equal(smooth_rotations(noisy, 0.0), noisy)


def test_filter_removes_noise_and_jitter():
    clean, noisy = _random_motion(jax.random.key(1))
    out = smooth_rotations(noisy, 1.0)

    def err_deg(a):
        return float(jnp.mean(rotations.geodesic_angle(rotations.sixd_to_matrix(a),
                                                       rotations.sixd_to_matrix(clean))))

    assert err_deg(out) < 0.6 * err_deg(noisy)  # closer to the clean track
    offsets = np.tile(np.array([0.0, 0.1, 0.0]), (22, 1))

    def jitter(a):
        _, pos = kinematics.forward_kinematics(rotations.sixd_to_matrix(a), jnp.asarray(offsets))
        return float(np.linalg.norm(metrics.jerk(np.asarray(pos), 60.0), axis=-1).mean())

    assert jitter(out) < 0.3 * jitter(noisy)


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match=r"\(T, J, 6\)"):
        smooth_rotations(np.zeros((10, 22, 9)), 1.0)
    for shape in [(0, 22, 6), (22, 6), (1, 10, 22, 6)]:
        with pytest.raises(ValueError, match=r"T >= 1"):
            smooth_rotations(np.zeros(shape), 1.0)


def test_a_single_frame_is_its_own_average():
    # edge padding repeats the only frame: the normalised kernel returns it, re-orthonormalised
    d6 = np.random.default_rng(6).normal(size=(1, 3, 6)).astype(np.float32)
    want = np.asarray(rotations.matrix_to_sixd(rotations.sixd_to_matrix(d6)))
    np.testing.assert_allclose(np.asarray(smooth_rotations(d6, 1.0)), want, atol=1e-6)  # f32


def test_default_sigma_is_the_measured_one_frame():
    # the module docstring's measurement chose sigma = 1 frame (jitter 0.22 -> 0.09 km/s^3)
    assert smoothing.DEFAULT_SIGMA == 1.0


@pytest.fixture(scope="module")
def tiny_dit_params():
    config = get_config("tiny")
    params = models.init_params(jax.random.key(0), config.model)
    clean, _ = _random_motion(jax.random.key(2), t=50)
    glob, pos = kinematics.forward_kinematics(rotations.sixd_to_matrix(clean),
                                              skeleton.default_rest_offsets())
    return params, config, tracking.sparse_signal(glob, pos)


def test_predict_sequence_applies_it_before_the_fit(tiny_dit_params):
    params, config, sparse = tiny_dit_params
    key = jax.random.key(3)
    raw = predict_sequence(params, config, sparse, key, steps=2)
    smoothed = predict_sequence(params, config, sparse, key, steps=2, smooth_sigma=1.0)
    np.testing.assert_allclose(smoothed, smooth_rotations(raw, 1.0), atol=1e-6)
    assert not np.allclose(smoothed, raw, atol=1e-4)


def test_cli_choice_follows_the_fit_rule():
    from types import SimpleNamespace

    from bodiff_jax.commands import _common as C
    from bodiff_jax.errors import UserError

    dit = get_config("tiny")
    trained = SimpleNamespace(kind="checkpoint", config=dit)
    official = SimpleNamespace(kind="official", config=dit)
    assert C.smooth_sigma_for("auto", trained) == C.DEFAULT_SMOOTH_SIGMA > 0
    assert C.smooth_sigma_for("auto", official) == 0.0  # the official test script's output
    assert C.smooth_sigma_for("2.5", official) == 2.5
    for bad in ("-1", "soft", "inf"):
        with pytest.raises(UserError, match="--smooth"):
            C.smooth_sigma_for(bad, trained)
