"""Noise schedules and respacing: identities of the tables and improved-diffusion's spacing."""

import dataclasses

import numpy as np
import pytest

from bodiff_jax.diffusion import schedule as S


@pytest.mark.parametrize("name", ["linear", "cosine"])
def test_alphas_cumprod_strictly_decreasing_in_unit_interval(name):
    tables = S.schedule_tables(S.base_betas(S.DiffusionConfig(schedule=name)))
    abar = tables["alphas_cumprod"]
    assert abar.shape == (1000,)
    assert np.all(np.diff(abar) < 0)
    assert 0 < abar[-1] < abar[0] < 1


def test_linear_endpoints_and_scaling():
    # Exact linspace endpoints: float64, no accumulated error.
    np.testing.assert_allclose(S.linear_betas(1000)[[0, -1]], [1e-4, 0.02], rtol=1e-12)
    np.testing.assert_allclose(S.linear_betas(100)[[0, -1]], [1e-3, 0.2], rtol=1e-12)


def test_tables_match_their_definitions():
    sched = S.make_schedule(S.DiffusionConfig())
    betas = S.linear_betas(1000)
    abar = np.cumprod(1 - betas)
    abar_prev = np.append(1.0, abar[:-1])
    post_var = betas * (1 - abar_prev) / (1 - abar)
    # float32 tables cast once from float64: relative error ~ float32 epsilon (6e-8).
    tol = {"rtol": 2e-6, "atol": 0}
    np.testing.assert_allclose(sched.alphas_cumprod, abar, **tol)
    np.testing.assert_allclose(sched.alphas_cumprod_prev, abar_prev, **tol)
    np.testing.assert_allclose(sched.posterior_variance[1:], post_var[1:], **tol)
    np.testing.assert_allclose(sched.posterior_log_variance_clipped[0], np.log(post_var[1]), **tol)
    np.testing.assert_allclose(
        sched.posterior_log_variance_clipped[1:], np.log(post_var[1:]), **tol
    )
    np.testing.assert_allclose(sched.sqrt_recipm1_alphas_cumprod, np.sqrt(1 / abar - 1), **tol)
    np.testing.assert_allclose(
        sched.posterior_mean_coef1, betas * np.sqrt(abar_prev) / (1 - abar), **tol
    )
    np.testing.assert_allclose(sched.log_betas, np.log(betas), **tol)
    assert sched.alphas_cumprod.dtype == np.float32
    assert sched.timestep_map.dtype == np.int32
    np.testing.assert_array_equal(sched.timestep_map, np.arange(1000))


def test_ddim50_is_the_stride_20_set():
    assert S.space_timesteps(1000, "ddim50") == list(range(0, 1000, 20))
    with pytest.raises(ValueError, match="integer stride"):
        S.space_timesteps(10, "ddim7")  # no stride gives exactly 7 of 10 steps


def test_section_counts_example():
    # improved-diffusion's docstring example, at T = 100: sections of 34, 33, 33 steps,
    # strided to 10, 15 and 20 steps (fractional stride, both ends, round half to even).
    steps = S.space_timesteps(100, "10,15,20")
    assert len(steps) == 45
    assert steps[:10] == [0, 4, 7, 11, 15, 18, 22, 26, 29, 33]  # stride 33 / 9
    assert steps[10:25] == [34, 36, 39, 41, 43, 45, 48, 50, 52, 55, 57, 59, 61, 64, 66]  # 32 / 14
    assert steps[25] == 67 and steps[-1] == 99
    assert S.space_timesteps(100, [10, 15, 20]) == steps
    with pytest.raises(ValueError, match="cannot divide"):
        S.space_timesteps(10, "6,6")


@pytest.mark.parametrize("spec", ["ddim50", "10,15,20", "7"])
def test_respaced_abar_equals_original_at_kept_steps(spec):
    config = S.DiffusionConfig()
    sched = S.respace(config, spec)
    kept = np.asarray(S.space_timesteps(1000, spec))
    np.testing.assert_array_equal(sched.timestep_map, kept)
    abar = np.cumprod(1 - S.linear_betas(1000))
    # float32 tables computed in float64: relative error ~ float32 epsilon.
    np.testing.assert_allclose(sched.alphas_cumprod, abar[kept], rtol=2e-6)
    betas = np.asarray(sched.betas, np.float64)
    assert np.all(np.diff(sched.alphas_cumprod) < 0)
    assert np.all((betas > 0) & (betas < 1))


def test_respace_a_schedule_composes_the_timestep_map():
    config = S.DiffusionConfig()
    inner = S.respace(config, "ddim100")  # 0, 10, .., 990
    outer = S.respace(inner, [0, 2, 4])  # respaced indices of inner
    np.testing.assert_array_equal(outer.timestep_map, [0, 20, 40])
    # From float32 abar of `inner`: float32 rounding of those tables only.
    np.testing.assert_allclose(
        outer.alphas_cumprod, S.respace(config, [0, 20, 40]).alphas_cumprod, rtol=1e-6
    )


def test_sampling_schedule_falls_back_to_sections():
    config = S.DiffusionConfig()
    assert S.sampling_schedule(config, 50).timestep_map.tolist() == list(range(0, 1000, 20))
    odd = S.sampling_schedule(config, 999)  # no stride gives 999: evenly spaced, both ends
    assert (
        odd.num_steps == 999 and int(odd.timestep_map[0]) == 0 and int(odd.timestep_map[-1]) == 999
    )
    assert S.sampling_schedule(config, 1000).num_steps == 1000


def test_bad_configs_raise():
    with pytest.raises(ValueError, match="schedule"):
        S.DiffusionConfig(schedule="quadratic")
    with pytest.raises(ValueError, match="respacing"):
        S.space_timesteps(1000, "ddimx")


def test_defaults_are_the_official_process():
    # the official model: T = 1000 linear betas, hybrid loss with both weights 1, learned
    # variance, eps prediction (docs/REFERENCE.md section 7); official weights need these
    config = S.DiffusionConfig()
    assert (config.num_timesteps, config.schedule, config.mse_weight, config.vb_weight,
            config.learn_sigma, config.predict) == (1000, "linear", 1.0, 1.0, True, "eps")
    with pytest.raises(dataclasses.FrozenInstanceError):  # hashable: a static jit argument
        config.num_timesteps = 10
    with pytest.raises(TypeError):
        S.DiffusionConfig(1000)  # keyword-only
    assert S.make_schedule(config).num_steps == 1000


def test_smallest_accepted_sizes():
    assert S.DiffusionConfig(num_timesteps=2).num_timesteps == 2
    with pytest.raises(ValueError, match=">= 2"):
        S.DiffusionConfig(num_timesteps=1)
    assert S.sampling_schedule(S.DiffusionConfig(), 2).num_steps == 2
    with pytest.raises(ValueError, match=">= 2"):
        S.sampling_schedule(S.DiffusionConfig(), 1)
    tables = S.schedule_tables(np.array([0.5, 1.0]))  # betas in (0, 1]: 1 is allowed
    assert tables["alphas_cumprod"][-1] == 0.0
    for bad in (np.array([0.5]), np.array([0.0, 0.5]), np.array([0.5, 1.5]),
                np.array([[0.1, 0.2]])):
        with pytest.raises(ValueError, match="betas"):
            S.schedule_tables(bad)


def test_respaced_betas_bounds():
    abar = np.cumprod(1 - S.linear_betas(10))
    betas, kept = S.respaced_betas(abar, [0, 9])  # both ends of the table are valid
    np.testing.assert_allclose(betas, [1 - abar[0], 1 - abar[9] / abar[0]], rtol=1e-15)
    assert kept.tolist() == [0, 9]
    for bad in ([3], [-1, 5], [5, 10]):
        with pytest.raises(ValueError, match="respacing"):
            S.respaced_betas(abar, bad)


def test_sections_by_hand():
    # T = 11 in sections of 6 and 5 (the first T % 2 sections one longer): 3 steps over 0..5
    # with stride 2.5 (0, 2.5 -> 2 half to even, 5) and 2 over 6..10 (6, 10)
    assert S.space_timesteps(11, "3,2") == [0, 2, 5, 6, 10]
    assert S.space_timesteps(10, "1") == [0]
    assert S.space_timesteps(10, "4") == [0, 3, 6, 9]
    assert S.space_timesteps(10, "10") == list(range(10))  # a section may keep every step
    assert S.space_timesteps(12, "ddim12") == list(range(12))
    for bad in ("0", "3,0", ""):
        with pytest.raises(ValueError):
            S.space_timesteps(10, bad)
