"""The scan samplers against naive NumPy loops, with fake denoisers (pure functions)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bodiff_jax.inference import sequence as inference, window_plan
from bodiff_jax.diffusion import sampler as SM
from bodiff_jax.diffusion import schedule as S

W, STRIDE, J, C = 41, 20, 22, 6
CONFIG = S.DiffusionConfig()


def fake_model(x, t, s):
    """Stand-in denoiser (B, W, J, C), t (B,) or (), (B, W, 54) -> (B, W, J, 2C); frames
    interact through the window mean, so window fusion matters."""
    t = jnp.broadcast_to(jnp.reshape(t, (-1,)), (x.shape[0],)).astype(x.dtype)[:, None, None, None]
    ctx = x.mean(axis=1, keepdims=True)
    eps = jnp.tanh(0.7 * x + 0.3 * ctx + 0.1 * s[..., None, :C] + 1e-3 * t)
    v = jnp.tanh(0.4 * x - 0.2 * ctx + 0.05 * s[..., None, C : 2 * C])
    return jnp.concatenate([eps, v], axis=-1)


def fake_model_np(x, t, s):
    t = np.float64(t)
    ctx = x.mean(axis=0, keepdims=True)
    eps = np.tanh(0.7 * x + 0.3 * ctx + 0.1 * s[:, None, :C] + 1e-3 * t)
    v = np.tanh(0.4 * x - 0.2 * ctx + 0.05 * s[:, None, C : 2 * C])
    return eps, v


def np_tables(steps):
    abar = np.cumprod(1 - S.linear_betas(1000))
    betas, kept = S.respaced_betas(abar, S.space_timesteps(1000, f"ddim{steps}"))
    return S.schedule_tables(betas, kept)


def reference_official(x_init, sparse, starts, steps, noise_fn, *, fuse_each_step=True):
    """The official test script's loop (docs/REFERENCE.md section 9), written naively in float64 NumPy:
    per step, every window's clipped-x0 posterior mean, averaged per frame; std =
    sqrt(sum of variances) / count; noise at positions p <= num_reverse - 50.
    fuse_each_step=False: windows run independently, averaged at the end (no noise)."""
    tb = np_tables(steps)
    n_rev = (999 * steps) // 1000
    x = x_init.astype(np.float64).copy()
    xs = [x[s : s + W].copy() for s in starts]
    for p in range(n_rev):
        i = n_rev - 1 - p
        t = tb["timestep_map"][i]
        sum_mean, sum_var, count = np.zeros_like(x), np.zeros_like(x), np.zeros(len(x))
        for k, s in enumerate(starts):
            xw = x[s : s + W] if fuse_each_step else xs[k]
            eps, v = fake_model_np(xw, t, sparse[s : s + W])
            x0 = np.clip(
                tb["sqrt_recip_alphas_cumprod"][i] * xw
                - tb["sqrt_recipm1_alphas_cumprod"][i] * eps,
                -1,
                1,
            )
            mean = tb["posterior_mean_coef1"][i] * x0 + tb["posterior_mean_coef2"][i] * xw
            frac = (v + 1) / 2
            logvar = (
                frac * tb["log_betas"][i] + (1 - frac) * tb["posterior_log_variance_clipped"][i]
            )
            if fuse_each_step:
                sum_mean[s : s + W] += mean
                sum_var[s : s + W] += np.exp(logvar)
                count[s : s + W] += 1
            else:
                xs[k] = mean
        if fuse_each_step:
            mean = sum_mean / count[:, None, None]
            std = np.sqrt(sum_var) / count[:, None, None]
            x = mean + std * noise_fn(p) if p <= n_rev - 50 else mean
    if not fuse_each_step:
        total, count = np.zeros_like(x), np.zeros(len(x))
        for k, s in enumerate(starts):
            total[s : s + W] += xs[k]
            count[s : s + W] += 1
        x = total / count[:, None, None]
    return x


def run_core(
    model_fn,
    num_frames,
    steps,
    *,
    rule="official",
    eta=0.0,
    seed=0,
    fusion="step",
    window_chunk=None,
    init=None,
    sparse=None,
    clip_x0=True,
):
    """Plan windows, pad, and run the jitted scan sampler; returns (x (T, J, C), plan, key)."""
    rng = np.random.default_rng(seed)
    plan = window_plan.plan_windows(num_frames, W, STRIDE, window_chunk=window_chunk)
    init = rng.standard_normal((num_frames, J, C)).astype(np.float32) if init is None else init
    sparse = rng.standard_normal((num_frames, 54)).astype(np.float32) if sparse is None else sparse
    n_rev = SM.num_reverse_steps(rule, steps)
    opts = SM.StepOptions(
        rule=rule, num_reverse=n_rev, eta=eta, clip_x0=clip_x0, window=W, chunk=plan.chunk
    )
    key = jax.random.key(seed)
    fn = jax.jit(functools.partial(SM.run_sampler, model_fn, opts=opts, fusion=fusion))
    out = fn(
        S.sampling_schedule(CONFIG, steps),
        inference.pad_sequence(jnp.asarray(init), plan),
        inference.pad_sequence(jnp.asarray(sparse), plan),
        jnp.asarray(plan.starts),
        jnp.asarray(plan.weights),
        jnp.asarray(plan.counts),
        key,
    )
    return np.asarray(inference.unpad_sequence(out, plan)), plan, key, init, sparse


def true_noise_model(x0_seq):
    """A denoiser that knows the clean sequence: eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t)
    with abar of the ORIGINAL 1000-step schedule at the t it is given, so it is exact only if
    the sampler passes original timesteps. sparse[..., 0] carries each frame's index."""
    abar = jnp.asarray(np.cumprod(1 - S.linear_betas(1000)), jnp.float32)
    x0_seq = jnp.asarray(x0_seq)

    def model(x, t, s):
        t = jnp.broadcast_to(jnp.reshape(t, (-1,)), (x.shape[0],))
        x0 = x0_seq[s[..., 0].astype(jnp.int32)]  # (B, W, J, C)
        a = abar[t][:, None, None, None]
        eps = (x - jnp.sqrt(a) * x0) / jnp.sqrt(1 - a)
        return jnp.concatenate([eps, jnp.zeros_like(eps)], axis=-1)

    return model


def index_sparse(num_frames):
    sparse = np.zeros((num_frames, 54), np.float32)
    sparse[:, 0] = np.arange(num_frames)
    return sparse


def test_plan_covers_every_frame_and_aligns_the_last_window():
    for t in (41, 60, 61, 100, 30, 1000):
        plan = window_plan.plan_windows(t, W, STRIDE)
        real = plan.starts[: plan.num_windows]
        eff = t + plan.front_pad
        assert real[-1] == eff - W and np.all(np.diff(real) > 0)
        assert np.all(plan.counts[:eff] >= 1) and np.all(plan.counts[eff:] == 0)
        assert plan.padded_windows == window_plan.bucket_windows(plan.num_windows) >= plan.num_windows
        assert plan.padded_windows % plan.chunk == 0
    assert window_plan.plan_windows(30, W, STRIDE).front_pad == 11
    np.testing.assert_array_equal(window_plan.plan_windows(70, W, STRIDE).starts, [0, 20, 29])
    # T = 6400 at stride 20: 319 windows, padded to 320 (not 512) and chunked below 256.
    big = window_plan.plan_windows(6400, W, STRIDE)
    assert (big.num_windows, big.padded_windows, big.chunk) == (319, 320, 160)


@pytest.mark.parametrize("steps", [10, 100])  # 9 steps without noise; 99 with noise at p <= 49
def test_official_fusion_equals_naive_numpy_loop(steps):
    got, plan, key, init, sparse = run_core(fake_model, 70, steps)
    tp = plan.padded_frames
    ref = reference_official(
        init,
        sparse,
        plan.starts[: plan.num_windows],
        steps,
        lambda p: np.asarray(SM.step_noise(key, p, (tp, J, C)))[:70],
    )
    # float32 scan vs float64 loop over up to 99 steps: the clipped, contracting updates keep
    # the accumulated rounding near 1e-6 (measured; x is O(1)): 10x margin.
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5)


def test_end_fusion_equals_independent_windows_averaged_once():
    got, plan, _, init, sparse = run_core(fake_model, 70, 10, fusion="end")
    ref = reference_official(
        init, sparse, plan.starts[: plan.num_windows], 10, None, fuse_each_step=False
    )
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5)  # as above, 9 steps in float32


def test_single_window_official_is_plain_ancestral_posterior_mean():
    got, _, _, init, sparse = run_core(fake_model, W, 10)
    sched = S.sampling_schedule(CONFIG, 10)
    from bodiff_jax.diffusion.gaussian import p_mean_variance, split_model_output

    x = jnp.asarray(init)[None]
    for i in range(8, -1, -1):  # 9 = floor(999 * 10 / 1000) steps, no noise
        eps, v = split_model_output(
            fake_model(x, sched.timestep_map[i][None], jnp.asarray(sparse)[None]), C
        )
        x = p_mean_variance(sched, x, jnp.asarray([i]), eps, v, clip_x0=True)["mean"]
    # Same float32 operations, fused (scan / jit) vs eager: rounding only.
    np.testing.assert_allclose(got, np.asarray(x[0]), rtol=0, atol=1e-5)


def test_official_50_runs_49_steps_with_the_original_timesteps():
    seen = []

    def recording_model(x, t, s):
        jax.debug.callback(lambda tt: seen.append(int(np.ravel(tt)[0])), t, ordered=True)
        return fake_model(x, t, s)

    run_core(recording_model, W, 50)
    assert seen == list(range(960, -1, -20))  # 49 steps: respaced indices 48 .. 0


@pytest.mark.parametrize(
    "rule,steps,fusion", [("ddim", 20, "step"), ("official", 50, "step"), ("ddim", 20, "end")]
)
def test_true_noise_model_recovers_x0_exactly(rule, steps, fusion):
    t = 70
    x0 = np.random.default_rng(5).uniform(-0.9, 0.9, (t, J, C)).astype(np.float32)
    got, *_ = run_core(
        true_noise_model(x0), t, steps, rule=rule, fusion=fusion, sparse=index_sparse(t)
    )
    # x0_hat = x_t / sqrt(abar) - sqrt(1/abar - 1) eps is exact up to float32 rounding,
    # amplified by 1 / sqrt(abar_980) ~ 150 at the first step; the last step (t = 0) re-derives
    # x0 from an x_t within ~1e-4 of x0 with abar_0 ~ 1, so the result is at ~1e-5.
    np.testing.assert_allclose(got, x0, rtol=0, atol=2e-5)


def test_noisy_rules_are_deterministic_and_use_the_key():
    a, *_ = run_core(fake_model, 70, 10, rule="ddpm", seed=1)
    b, *_ = run_core(fake_model, 70, 10, rule="ddpm", seed=1)
    np.testing.assert_array_equal(a, b)
    rng = np.random.default_rng(1)
    fixed = {
        "init": rng.standard_normal((70, J, C)).astype(np.float32),
        "sparse": rng.standard_normal((70, 54)).astype(np.float32),
    }
    c, *_ = run_core(fake_model, 70, 10, rule="ddim", eta=1.0, seed=2, **fixed)
    d, *_ = run_core(fake_model, 70, 10, rule="ddim", eta=0.0, seed=2, **fixed)
    e, *_ = run_core(fake_model, 70, 10, rule="ddim", eta=0.0, seed=3, **fixed)
    assert np.abs(c - d).max() > 1e-3  # eta > 0 adds noise
    np.testing.assert_array_equal(d, e)  # eta = 0 is deterministic given the start
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(c))


@pytest.mark.parametrize("num_frames,chunk", [(140, 2), (360, 1)])
def test_chunked_windows_equal_one_chunk(num_frames, chunk):
    # 140 frames: 6 windows in chunks of 2; 360: 17 windows padded to 18, in chunks of 1, so
    # the last chunk holds only padding (skipped).
    one, plan1, *_ = run_core(fake_model, num_frames, 100, seed=4)
    many, plan2, *_ = run_core(fake_model, num_frames, 100, seed=4, window_chunk=chunk)
    assert plan1.chunk == plan1.padded_windows and plan2.chunk == chunk
    # Same sums in another order (scatter-adds per chunk): float32 rounding, 99 steps.
    np.testing.assert_allclose(one, many, rtol=0, atol=1e-5)


def test_bucket_windows():
    assert [window_plan.bucket_windows(n) for n in (1, 16, 17, 19, 33, 319, 10_800)] == [
        1,
        16,
        18,
        20,
        36,
        320,
        11_264,
    ]
    for n in range(1, 5000, 7):
        b = window_plan.bucket_windows(n)
        assert n <= b <= 1.125 * n + 1
        assert b.bit_length() - ((b & -b).bit_length() - 1) <= 4  # at most 4 significant bits


def test_bad_options_raise():
    with pytest.raises(ValueError, match="sampler"):
        SM.StepOptions(rule="euler")
    with pytest.raises(ValueError, match="no reverse step"):
        SM.num_reverse_steps("official", 1)
    with pytest.raises(ValueError, match="stride"):
        window_plan.plan_windows(100, 41, 0)


def test_ddpm_keeps_the_learned_variance_in_range_official_does_not():
    # v = 20 (seen at small t from an undertrained model) lies far outside the learned range
    # [-1, 1]; ddpm clips it to beta_t, the official rule keeps the improved-diffusion formula
    # (frac = (v + 1) / 2 extrapolated), which the official script would also compute.
    sched = S.sampling_schedule(CONFIG, 50)
    x = jnp.zeros((1, W, J, C))
    out = jnp.concatenate([jnp.zeros((1, W, J, C)), jnp.full((1, W, J, C), 20.0)], axis=-1)
    i = jnp.asarray([1])
    beta = float(sched.betas[1])
    beta_tilde = float(np.exp(sched.posterior_log_variance_clipped[1]))
    _, var_ddpm = SM.step_proposal(sched, x, i, out, SM.StepOptions(rule="ddpm"))
    _, var_off = SM.step_proposal(sched, x, i, out, SM.StepOptions(rule="official"))
    # float32 exp(log beta): relative rounding ~1e-7; 1e-5 leaves margin.
    np.testing.assert_allclose(np.asarray(var_ddpm), beta, rtol=1e-5)
    frac = 10.5
    expected_off = np.exp(frac * np.log(beta) + (1 - frac) * np.log(beta_tilde))
    np.testing.assert_allclose(np.asarray(var_off), expected_off, rtol=1e-4)
    assert expected_off > 10 * beta  # the extrapolation the clip guards against


def test_step_options_defaults_are_the_official_run():
    # the official test script: 49 reverse steps of "ddim50", x0 clipped, learned variance,
    # 41-frame windows, eps prediction; one window per network call
    o = SM.StepOptions()
    assert (o.rule, o.num_reverse, o.eta, o.clip_x0, o.learn_sigma, o.window, o.chunk,
            o.shared_t, o.predict, o.final_estimate) == (
        "official", 49, 0.0, True, True, 41, 1, False, "eps", False)
    with pytest.raises(dataclasses.FrozenInstanceError):  # a static jit argument
        o.eta = 1.0
    with pytest.raises(TypeError):
        SM.StepOptions("ddim")  # keyword-only
    assert SM.official_num_reverse(50) == 49 and SM.official_num_reverse(1000) == 999
    assert SM.official_num_reverse(2) == 1 and SM.official_num_reverse(1) == 0
    assert SM.num_reverse_steps("official", 2) == 1 and SM.num_reverse_steps("ddim", 1) == 1
    assert SM.num_reverse_steps("ddpm", 7) == 7
    with pytest.raises(ValueError, match="no reverse step"):
        SM.num_reverse_steps("official", 1)


def test_step_options_smallest_valid_values():
    assert SM.StepOptions(num_reverse=1).num_reverse == 1
    assert SM.StepOptions(rule="ddim", eta=0.0).eta == 0.0
    assert SM.StepOptions(num_reverse=2, final_estimate=True).final_estimate
    for bad in ({"num_reverse": 0}, {"eta": -0.1}, {"num_reverse": 1, "final_estimate": True}):
        with pytest.raises(ValueError):
            SM.StepOptions(**bad)


def test_which_steps_add_noise():
    # official: noise iff position p <= num_reverse - 50 (the script's literal 50)
    assert SM.StepOptions(num_reverse=50).may_add_noise
    assert not SM.StepOptions(num_reverse=49).may_add_noise
    gate = functools.partial(SM.noise_gate, SM.StepOptions(num_reverse=50))
    assert float(gate(jnp.int32(0), jnp.int32(49))) == 1.0
    assert float(gate(jnp.int32(1), jnp.int32(48))) == 0.0
    assert not SM.StepOptions(rule="ddim", eta=0.0).may_add_noise
    assert SM.StepOptions(rule="ddim", eta=0.1).may_add_noise
    assert SM.StepOptions(rule="ddpm").may_add_noise
    ddpm = SM.StepOptions(rule="ddpm", num_reverse=10)
    assert float(SM.noise_gate(ddpm, jnp.int32(9), jnp.int32(0))) == 0.0  # the last step
    assert float(SM.noise_gate(ddpm, jnp.int32(8), jnp.int32(1))) == 1.0
    fe = SM.StepOptions(rule="ddpm", num_reverse=10, final_estimate=True)
    assert float(SM.noise_gate(fe, jnp.int32(8), jnp.int32(1))) == 0.0  # lands on its x0
    assert float(SM.noise_gate(fe, jnp.int32(7), jnp.int32(2))) == 1.0
    pos, idx = SM.reverse_schedule(fe)
    assert pos.tolist() == list(range(9)) and idx.tolist() == list(range(9, 0, -1))
    pos, idx = SM.reverse_schedule(ddpm)
    assert idx.tolist() == list(range(9, -1, -1))


def test_final_estimate_lands_on_the_x0_estimate_at_index_1():
    sched = S.sampling_schedule(CONFIG, 10)
    rng = np.random.default_rng(7)
    x = jnp.asarray(rng.normal(size=(1, 5, 2, 6)), jnp.float32)
    out = jnp.asarray(0.3 * rng.normal(size=(1, 5, 2, 12)), jnp.float32)
    fe = SM.StepOptions(rule="ddpm", num_reverse=10, final_estimate=True, window=5)
    plain = SM.StepOptions(rule="ddpm", num_reverse=10, window=5)
    mean, var = SM.step_proposal(sched, x, jnp.asarray([1]), out, fe)
    x0 = SM.p_mean_variance(sched, x, jnp.asarray([1]), out[..., :6],
                            jnp.clip(out[..., 6:], -1, 1), clip_x0=True)["pred_x0"]
    np.testing.assert_array_equal(np.asarray(mean), np.asarray(x0))  # the same ops
    assert float(jnp.max(var)) == 0.0
    for i in (2, 5):  # every other step is the plain ancestral step
        got = SM.step_proposal(sched, x, jnp.asarray([i]), out, fe)
        want = SM.step_proposal(sched, x, jnp.asarray([i]), out, plain)
        np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(want[0]))
        np.testing.assert_array_equal(np.asarray(jnp.broadcast_to(got[1], want[0].shape)),
                                      np.asarray(jnp.broadcast_to(want[1], want[0].shape)))
