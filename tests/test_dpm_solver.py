"""DPM-Solver++(2M) in the fused sampler: a hand-derived three-step case, its first step is
DDIM's, and at many steps it converges to the same samples as DDIM."""

import jax
import jax.numpy as jnp
import numpy as np

from bodiff_jax.diffusion.schedule import DiffusionConfig, make_schedule, sampling_schedule
from bodiff_jax.inference.sequence import sample_with_apply

DC = DiffusionConfig(predict="x0", learn_sigma=False)
W, J, C = 9, 2, 6


def linear_x0(params, x_t, t, sparse):
    """A fake x0 network: x0_hat = 0.5 x_t (any t)."""
    del params, t, sparse
    return 0.5 * x_t


DC_EPS = DiffusionConfig(predict="eps", learn_sigma=False)


ABAR = np.asarray(make_schedule(DC_EPS).alphas_cumprod, np.float32)  # original timesteps


def gaussian_eps(params, x_t, t, sparse):
    """The exact eps of Gaussian data N(m, 0.5^2) per value, m = 0.5 tanh(sparse[0]): the
    probability-flow ODE is well defined, so any convergent solver reaches the same sample."""
    del params
    abar = jnp.asarray(ABAR)[t][..., None, None, None]
    m = 0.5 * jnp.tanh(sparse[..., :1, None])
    return jnp.sqrt(1 - abar) * (x_t - jnp.sqrt(abar) * m) / (abar * 0.25 + 1 - abar)


def _run(apply_fn, steps, sampler, frames=W, seed=0, dc=DC):
    rng = np.random.default_rng(seed)
    sparse = rng.normal(size=(frames, 54)).astype(np.float32) * 0.3
    noise = rng.normal(size=(frames, J, C)).astype(np.float32)
    out = sample_with_apply(apply_fn, None, sparse, jax.random.key(0), window=W, joints=J,
                            feats=C, steps=steps, stride=4, sampler=sampler, init_noise=noise,
                            clip_x0=False, diffusion_config=dc)
    return np.asarray(out), noise


def test_three_steps_by_hand():
    got, x = _run(linear_x0, 3, "dpmpp2m")
    sched = sampling_schedule(DC, 3)
    abar = np.asarray(sched.alphas_cumprod, np.float64)  # respaced indices 0, 1, 2
    lam = lambda a: np.log(np.sqrt(a) / np.sqrt(1 - a))
    x = x.astype(np.float64)
    # DC.predict "x0" ends on the x0 estimate of index 1 (final_estimate): steps 2 -> 1, then x0
    # step i = 2 -> 1, first order: (sigma_1 / sigma_2) x - alpha_1 (e^-h - 1) x0_2
    x0_2 = 0.5 * x
    h2 = lam(abar[1]) - lam(abar[2])
    x = np.sqrt(1 - abar[1]) / np.sqrt(1 - abar[2]) * x - np.sqrt(abar[1]) * np.expm1(-h2) * x0_2
    # step i = 1: the last visited index lands on its x0 estimate
    want = 0.5 * x
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)  # float32 tables and state


def test_five_steps_by_hand_use_the_second_order_term():
    got, x = _run(linear_x0, 5, "dpmpp2m")
    abar = np.asarray(sampling_schedule(DC, 5).alphas_cumprod, np.float64)
    lam = lambda a: np.log(np.sqrt(a) / np.sqrt(1 - a))
    sig = lambda a: np.sqrt(1 - a)
    x = x.astype(np.float64)

    def step(x, i, d):  # from respaced index i to i - 1 with the data estimate d
        h = lam(abar[i - 1]) - lam(abar[i])
        return sig(abar[i - 1]) / sig(abar[i]) * x - np.sqrt(abar[i - 1]) * np.expm1(-h) * d, h

    x0_4 = 0.5 * x
    x, h4 = step(x, 4, x0_4)  # first step: first order
    x0_3 = 0.5 * x
    h3 = lam(abar[2]) - lam(abar[3])
    r = h4 / h3
    x, _ = step(x, 3, (1 + 1 / (2 * r)) * x0_3 - x0_4 / (2 * r))  # second order
    x, _ = step(x, 2, 0.5 * x)  # into the final index: first order
    np.testing.assert_allclose(got, 0.5 * x, rtol=1e-5, atol=1e-6)  # then its x0 estimate


def test_first_step_is_ddim_and_many_steps_converge_to_ddim():
    # two steps: one first-order step (DDIM's formula rearranged), then both land on x0
    a, _ = _run(gaussian_eps, 2, "dpmpp2m", frames=21, dc=DC_EPS)
    b, _ = _run(gaussian_eps, 2, "ddim", frames=21, dc=DC_EPS)
    np.testing.assert_allclose(a, b, atol=1e-5)
    # an eps model ends at t = 0 whatever the step count: both discretise the same ODE
    ref, _ = _run(gaussian_eps, 1000, "ddim", frames=21, dc=DC_EPS)
    dpm_many, _ = _run(gaussian_eps, 250, "dpmpp2m", frames=21, dc=DC_EPS)
    dpm_few, _ = _run(gaussian_eps, 20, "dpmpp2m", frames=21, dc=DC_EPS)
    ddim_few, _ = _run(gaussian_eps, 20, "ddim", frames=21, dc=DC_EPS)
    scale = np.abs(ref).max()
    err = lambda x: np.abs(x - ref).max() / scale
    # the converged sample within DDIM-1000's own first-order error (measured 3.6e-3)
    assert err(dpm_many) < 1e-2, err(dpm_many)
    # at 20 steps the second-order solver is far closer to it (measured 0.04 vs 0.14)
    assert err(dpm_few) < 0.5 * err(ddim_few), (err(dpm_few), err(ddim_few))
