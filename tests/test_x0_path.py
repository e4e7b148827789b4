"""The CPU recipe's sampling path on a model trained for seconds: the sampler's output must
be at least as close to the ground truth as its own x0 estimate one step earlier.

The defect this guards against: with x0 prediction and the learned-variance vb term, the
vb term at small t (posterior variance ~1e-4) dominated the gradient through the shared
trunk, and the t = 0 prediction — the sampler's last network call, the one its output
inherits — became the model's worst (13x the t >= 100 error after 10 minutes of training).
Measured with this test's model: that recipe gave an output 1.5-1.9x worse than the
estimate one step earlier; x0 with a fixed variance but a final network call at t = 0 still
1.04-1.16x; the recipe (fixed variance, the chain ending on the last estimate before t = 0)
passes.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from bodiff_jax.geometry import kinematics, rotations, skeleton, tracking
from bodiff_jax import models
from bodiff_jax.training import losses as L
from bodiff_jax.configs import recipes
from bodiff_jax.diffusion import gaussian as G
from bodiff_jax.diffusion import schedule as S
from bodiff_jax.inference.sequence import sample_sequence

W = 21


def _windows(count: int, seed: int):
    """count smooth random motions of W frames: local 6D (count, W, 22, 6), sparse (.., 54)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(0.0, 0.3, (count, 1, 22, 3))
    aa = base + np.cumsum(rng.normal(0.0, 0.02, (count, W + 1, 22, 3)), axis=1)
    local = rotations.axis_angle_to_matrix(jnp.asarray(aa, jnp.float32))
    glob, pos = kinematics.forward_kinematics(local, skeleton.default_rest_offsets())
    sparse = tracking.sparse_signal(glob, pos)
    return rotations.matrix_to_sixd(local)[:, 1:], sparse


def _train(diffusion: S.DiffusionConfig, model, x0, sparse, steps: int):
    params = models.init_params(jax.random.key(0), model)
    opt = optax.adam(2e-3)
    state = opt.init(params)

    @jax.jit
    def step(params, state, key):
        (_, _), grads = jax.value_and_grad(L.diffusion_loss, has_aux=True)(
            params, model, diffusion, key, {"x0": x0, "sparse": sparse})
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state

    for i in range(steps):
        params, state = step(params, state, jax.random.key(100 + i))
    return params


def _ddim_estimates(params, model, diffusion, sparse, init, steps: int):
    """A plain DDIM (eta 0) chain over the sampler's kept steps: the x0 estimates of every
    step and the final state, for one window (W frames). With x0 prediction the chain ends
    at respaced index 1 on its x0 estimate (no network call at t = 0)."""
    sched = S.sampling_schedule(diffusion, steps)
    x = init[None]
    estimates = []
    last = 1 if diffusion.predict == "x0" else 0
    for i in range(steps - 1, last - 1, -1):
        t_orig = jnp.full((1,), sched.timestep_map[i], jnp.int32)
        out = models.denoise(params, model, x, t_orig, sparse[None])
        idx = jnp.full((1,), i, jnp.int32)
        pred, _ = G.split_model_output(out, 6, diffusion.learn_sigma)
        x0 = jnp.clip(G.pred_to_x0(sched, x, idx, pred, diffusion.predict), -1.0, 1.0)
        eps = G.predict_eps_from_x0(sched, x, idx, x0)
        abar_prev = 1.0 if i == last else sched.alphas_cumprod_prev[i]
        x = jnp.sqrt(abar_prev) * x0 + jnp.sqrt(1.0 - abar_prev) * eps
        estimates.append(x0[0])
    return estimates, x[0]


@pytest.fixture(scope="module")
def trained():
    diffusion = recipes.diffusion_config()
    model = dataclasses.replace(recipes.bodiffusion_model(), width=64, depth=1, heads=2,
                                window=W, learn_sigma=diffusion.learn_sigma)
    x0, sparse = _windows(16, seed=0)
    params = _train(diffusion, model, x0, sparse, steps=150)
    return diffusion, model, params, x0, sparse


def test_sampled_output_is_no_worse_than_the_estimate_one_step_earlier(trained):
    diffusion, model, params, x0, sparse = trained
    steps = 10
    worse = []
    for k in range(4):
        init = jax.random.normal(jax.random.key(10 + k), (W, 22, 6))
        estimates, final = _ddim_estimates(params, model, diffusion, sparse[k], init, steps)
        err_final = float(jnp.mean((final - x0[k]) ** 2))
        np.testing.assert_allclose(np.asarray(final), np.asarray(estimates[-1]), atol=1e-6)
        err_before = float(jnp.mean((estimates[-2] - x0[k]) ** 2))
        worse.append((err_final, err_before))
        # the loop above is the library's sampler: same kept steps, same result
        lib = sample_sequence(params, model, sparse[k], jax.random.key(0), steps=steps,
                              stride=W, sampler="ddim", init_noise=init,
                              diffusion_config=diffusion, fast=False)
        np.testing.assert_allclose(np.asarray(lib), np.asarray(final), atol=2e-4)
    # over the windows, the output is at least as close to the truth as the estimate before
    final, before = (sum(e) for e in zip(*worse))
    assert final <= before, worse


def _oracle_but_garbage_at_t0(params, x, t, s):
    """Returns the true x0 (params, indexed by sparse[..., 0]) except at t = 0: all ones."""
    x0 = params[s[..., 0].astype(jnp.int32)]
    t = jnp.broadcast_to(jnp.reshape(t, (-1,)), (x.shape[0],))[:, None, None, None]
    return jnp.where(t == 0, jnp.ones_like(x0), x0)


@pytest.mark.parametrize("rule", ["official", "ddim", "ddpm"])
def test_x0_samplers_never_call_the_network_at_t0(rule):
    from bodiff_jax.inference.sequence import sample_with_apply

    frames = 45
    x0 = jax.random.uniform(jax.random.key(7), (frames, 22, 6), minval=-0.9, maxval=0.9)
    sparse = np.zeros((frames, 54), np.float32)
    sparse[:, 0] = np.arange(frames)
    out = sample_with_apply(_oracle_but_garbage_at_t0, x0, sparse, jax.random.key(8), steps=10,
                            sampler=rule, diffusion_config=recipes.diffusion_config())
    np.testing.assert_allclose(np.asarray(out), np.asarray(x0), atol=1e-5)
