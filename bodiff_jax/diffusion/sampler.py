"""Whole-sequence samplers: one `lax.scan` over diffusion steps, windows fused per frame.

The reverse process runs on the sequence state x (T_pad, J, C). At every step the frames of
n overlapping windows are gathered ((n, W) indices), the network is applied to the windows in
chunks (an inner `lax.scan` over chunks of `chunk` windows), each window proposes a Gaussian
for x_{t-1} (mean, variance), and the proposals are fused per frame by a scatter-add:

    mean_f = sum_w mean_w,f / count_f      std_f = sqrt(sum_w var_w,f) / count_f
    x_{t-1, f} = mean_f + [noise at this step] * std_f * z_f,   z ~ N(0, I) (T_pad, J, C)

(docs/REFERENCE.md section 9: the official test script's fusion). Memory is O(T + chunk * W), never
O(windows * T). Windows padded to a bucket carry weight 0 (computed and ignored inside a
chunk with real windows; a chunk of padding alone is skipped by a `lax.cond`), so sequences
whose window counts share a bucket share one compiled program.

Step rules (`rule`), each a pure function of one chunk of windows:
- "official": ancestral posterior-mean step with the learned variance, x0 clipped (by the
  caller's clip_x0); noise only at reverse-step positions p <= num_reverse - 50 (p = 0 is the
  first, noisiest step), so never in the 49-step run of "ddim50".
- "ddpm": the same step with noise at every step but the last (t != 0), the learned variance
  clipped to its range [beta_tilde_t, beta_t] (v in [-1, 1]).
- "ddim": improved-diffusion's ddim_sample: eps re-derived from the (clipped) x0,
  x_{t-1} = sqrt(abar_{t-1}) x0 + sqrt(1 - abar_{t-1} - sigma^2) eps + sigma z,
  sigma = eta sqrt((1 - abar_{t-1}) / (1 - abar_t)) sqrt(1 - abar_t / abar_{t-1}).
- "dpmpp2m": DPM-Solver++(2M) (Lu et al. 2022, the multistep second-order solver of the
  diffusion ODE in data prediction), deterministic. The windows' (clipped) x0 predictions are
  fused per frame, then with alpha = sqrt(abar), sigma = sqrt(1 - abar), lambda =
  log(alpha / sigma) and h = lambda_{t-1} - lambda_t:
      x_{t-1} = (sigma_{t-1} / sigma_t) x_t - alpha_{t-1} expm1(-h) D,
      D = x0_t (first and last step), else (1 + 1/(2r)) x0_t - x0_prev / (2r), r = h_prev / h;
  the first-order step is exactly DDIM's (eta 0), the last one lands on x0_t. For eps or x0
  networks alike (x0 comes from p_mean_variance).

`fusion="end"` is the paper's alternative: every window runs its own chain (its own state,
its own noise) and the windows' final samples are averaged once at the end.

model_fn(x_t (B, W, J, C), t (B,) int32 original timesteps, sparse (B, W, S)) -> (B, W, J, 2C);
with StepOptions.shared_t, t is one () int32 for the whole batch (models.denoise then computes
the timestep conditioning once).
Per-step keys are `fold_in(key, p)` for the reverse-step position p.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from bodiff_jax.diffusion.gaussian import (
    at_t,
    p_mean_variance,
    predict_eps_from_x0,
    split_model_output,
)
from bodiff_jax.diffusion.schedule import Schedule

SAMPLERS = ("official", "ddim", "ddpm", "dpmpp2m")
FUSIONS = ("step", "end", "taper")
OFFICIAL_NOISE_OFFSET = 50  # the literal of the official script: noise iff idx <= len(indices) - 50
ModelFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


# --------------------------------------------------------------------------- step counts


def official_num_reverse(steps: int) -> int:
    """Reverse steps of the official test script for respacing "ddim{steps}":
    floor(999 * steps / 1000) (49 for 50), over respaced indices num_reverse - 1 .. 0."""
    return (999 * steps) // 1000


def num_reverse_steps(sampler: str, steps: int) -> int:
    """How many reverse steps `sampler` runs over a schedule of `steps` respaced steps."""
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
    n = official_num_reverse(steps) if sampler == "official" else steps
    if n < 1:
        raise ValueError(f"sampler {sampler!r} with steps={steps} runs no reverse step")
    return n


# --------------------------------------------------------------------------- step rules


@dataclasses.dataclass(frozen=True, kw_only=True)
class StepOptions:
    """Static options of one sampler run (hashable: a jit static argument)."""

    rule: str = "official"  # "official" | "ddim" | "ddpm" | "dpmpp2m"
    num_reverse: int = 49  # reverse steps, respaced indices num_reverse - 1 .. 0
    eta: float = 0.0  # DDIM only
    clip_x0: bool = True
    learn_sigma: bool = True
    window: int = 41
    chunk: int = 1  # windows per network call
    shared_t: bool = False  # pass t as one () scalar for the whole chunk instead of (B,)
    predict: str = "eps"  # channels 0-5 of the network: "eps" (official), "x0" or "v"
    # End on the x0 estimate of respaced index 1 instead of calling the network at index 0
    # (t = 0): for x0 prediction, where an undertrained model's t = 0 output is no better than
    # its t = 1 one and the call only adds its error (see docs/REFERENCE.md and the x0-path
    # test). Off for the official eps path.
    final_estimate: bool = False
    # fusion="taper": each window's frames weighted by window_taper(window) in the per-step
    # average (the official "step" fusion weights them alike, so the mix of windows changes
    # abruptly where a window begins or ends: a seam every stride frames)
    taper: bool = False

    def __post_init__(self):
        if self.rule not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {self.rule!r}")
        if self.num_reverse < 1:
            raise ValueError(f"num_reverse must be >= 1, got {self.num_reverse}")
        if self.eta < 0:
            raise ValueError(f"eta must be >= 0, got {self.eta}")
        if self.final_estimate and self.num_reverse < 2:
            raise ValueError("final_estimate needs num_reverse >= 2")

    @property
    def may_add_noise(self) -> bool:
        """False when no step of this run can add noise (skips the variance bookkeeping)."""
        if self.rule == "official":
            return self.num_reverse - OFFICIAL_NOISE_OFFSET >= 0
        if self.rule == "ddim":
            return self.eta > 0
        return self.rule == "ddpm"


def step_proposal(sched: Schedule, x_w: jax.Array, i: jax.Array, out: jax.Array, opts: StepOptions):
    """One chunk's proposal for x_{t-1}: (mean (B, W, J, C), variance (B, W, J, C) or a
    broadcastable scalar) from x_t windows and the network output at respaced index i."""
    eps, v = split_model_output(out, x_w.shape[-1], opts.learn_sigma)
    if opts.rule == "ddpm" and v is not None:
        # Keep the learned variance inside its range [beta_tilde_t, beta_t]: an undertrained
        # model's v at small t (measured 5-22 on a CPU-trained one) extrapolates the log
        # interpolation to variances ~1e3 x beta_t, and the ancestral chain explodes.
        v = jnp.clip(v, -1.0, 1.0)
    pmv = p_mean_variance(sched, x_w, i, eps, v, clip_x0=opts.clip_x0, predict=opts.predict)
    if opts.final_estimate:  # the last step (index 1) lands on its x0 estimate, noise-free
        last = i == 1
        mean, var = _proposal(sched, x_w, i, pmv, opts)
        return jnp.where(last, pmv["pred_x0"], mean), jnp.where(last, 0.0, var)
    return _proposal(sched, x_w, i, pmv, opts)


def _proposal(sched: Schedule, x_w: jax.Array, i: jax.Array, pmv: dict, opts: StepOptions):
    if opts.rule in ("official", "ddpm"):
        return pmv["mean"], pmv["variance"]
    # DDIM (improved-diffusion ddim_sample), eps re-derived from the processed x0.
    x0 = pmv["pred_x0"]
    eps = predict_eps_from_x0(sched, x_w, i, x0)
    abar = at_t(sched.alphas_cumprod, i, x_w.ndim)
    abar_prev = at_t(sched.alphas_cumprod_prev, i, x_w.ndim)
    sigma = opts.eta * jnp.sqrt((1.0 - abar_prev) / (1.0 - abar)) * jnp.sqrt(1.0 - abar / abar_prev)
    mean = x0 * jnp.sqrt(abar_prev) + jnp.sqrt(jnp.maximum(1.0 - abar_prev - sigma**2, 0.0)) * eps
    return mean, sigma**2


def noise_gate(opts: StepOptions, position: jax.Array, i: jax.Array) -> jax.Array:
    """1.0 where this reverse step adds noise, else 0.0 (a traced scalar)."""
    if opts.rule == "official":
        on = position <= opts.num_reverse - OFFICIAL_NOISE_OFFSET
    else:
        on = i > (1 if opts.final_estimate else 0)
    return on.astype(jnp.float32)


def step_noise(key: jax.Array, position, shape, dtype=jnp.float32) -> jax.Array:
    """The standard normal noise of reverse-step position p: normal(fold_in(key, p), shape)."""
    return jax.random.normal(jax.random.fold_in(key, position), shape, dtype)


def reverse_schedule(opts: StepOptions):
    """(positions (N,), respaced indices (N,)): p = 0 .. N-1 visits i = N-1 .. 0 (with
    final_estimate, p = 0 .. N-2 visits i = N-1 .. 1: index 0 is never run)."""
    count = opts.num_reverse - (1 if opts.final_estimate else 0)
    positions = jnp.arange(count, dtype=jnp.int32)
    return positions, opts.num_reverse - 1 - positions


def _model_t(t_orig: jax.Array, opts: StepOptions) -> jax.Array:
    return t_orig.astype(jnp.int32) if opts.shared_t else jnp.full((opts.chunk,), t_orig, jnp.int32)


# --------------------------------------------------------------------------- fused sampler


def _check_chunks(n_pad: int, chunk: int) -> int:
    if chunk < 1 or n_pad % chunk:
        raise ValueError(f"chunk {chunk} must divide the padded window count {n_pad}")
    return n_pad // chunk


def window_taper(window: int) -> jax.Array:
    """(W,) Hann weights sin^2(pi (k + 1) / (W + 1)), k = 0 .. W-1: 1 at the window's centre,
    falling to ~0.006 at its ends (never 0: a frame that only one window covers keeps it)."""
    k = jnp.arange(window, dtype=jnp.float32)
    return jnp.sin(jnp.pi * (k + 1.0) / (window + 1.0)) ** 2


def _frame_weights(opts: StepOptions, weights, counts, frame_idx, x_init):
    """(the (W,) weights of a window's frames, (T_pad, 1, 1) one over each frame's total
    weight): the Hann taper with opts.taper, else ones (each frame's count of windows)."""
    if opts.taper:
        taper = window_taper(opts.window).astype(x_init.dtype)  # (W,)
        norm = jnp.zeros(x_init.shape[0], x_init.dtype).at[frame_idx].add(
            weights.astype(x_init.dtype)[:, None] * taper[None, :])
        inv = jnp.where(norm > 0, 1.0 / jnp.where(norm > 0, norm, 1.0), 0.0)
        return taper, inv[:, None, None]
    taper = jnp.ones((opts.window,), x_init.dtype)
    return taper, (1.0 / jnp.maximum(counts, 1.0)).astype(x_init.dtype)[:, None, None]


def sample_fused(
    model_fn: ModelFn,
    sched: Schedule,
    x_init: jax.Array,
    sparse: jax.Array,
    starts: jax.Array,
    weights: jax.Array,
    counts: jax.Array,
    key: jax.Array,
    opts: StepOptions,
) -> jax.Array:
    """Per-step fused sampling (fusion="step"). Call under jit (opts static).

    x_init (T_pad, J, C) the state at respaced index num_reverse - 1 (pure noise);
    sparse (T_pad, S); starts (n_pad,) int window starts; weights (n_pad,) 1 real / 0 padding;
    counts (T_pad,) real windows covering each frame; key for the step noise.
    Returns x_0 (T_pad, J, C); frames covered by no real window come back as 0.
    """
    if opts.rule == "dpmpp2m":
        return sample_fused_dpmpp2m(model_fn, sched, x_init, sparse, starts, weights, counts,
                                    opts)
    n_pad = starts.shape[0]
    n_chunks = _check_chunks(n_pad, opts.chunk)
    frame_idx = starts[:, None] + jnp.arange(opts.window, dtype=starts.dtype)  # (n_pad, W)
    idx_chunks = frame_idx.reshape(n_chunks, opts.chunk, opts.window)
    w_chunks = weights.astype(x_init.dtype).reshape(n_chunks, opts.chunk)
    taper, inv_count = _frame_weights(opts, weights, counts, frame_idx, x_init)
    want_var = opts.may_add_noise

    def step(x, pos_i):
        position, i = pos_i
        t_orig = jnp.take(sched.timestep_map, i)

        def run_chunk(acc, chunk):
            idx, w = chunk  # (chunk, W), (chunk,)
            x_w = x[idx]  # (chunk, W, J, C)
            out = model_fn(x_w, _model_t(t_orig, opts), sparse[idx])
            mean, var = step_proposal(sched, x_w, i, out, opts)
            w4 = w[:, None, None, None] * taper[None, :, None, None]  # (chunk, W, 1, 1)
            acc_mean = acc[0].at[idx].add(mean * w4)
            if not want_var:
                return (acc_mean,), None
            var = jnp.broadcast_to(var, mean.shape)
            # the variance of a weighted mean: sum w^2 var / (sum w)^2 (w = 1: sum var / n^2)
            return (acc_mean, acc[1].at[idx].add(var * w4 * w4)), None

        def run_or_skip(acc, chunk):  # chunks of bucket padding alone cost nothing
            return jax.lax.cond(
                jnp.any(chunk[1] > 0), run_chunk, lambda a, _: (a, None), acc, chunk
            )

        zeros = jnp.zeros_like(x)
        acc0 = (zeros, zeros) if want_var else (zeros,)
        if n_chunks == 1:
            acc, _ = run_chunk(acc0, (idx_chunks[0], w_chunks[0]))
        else:
            acc, _ = jax.lax.scan(run_or_skip, acc0, (idx_chunks, w_chunks))
        x_next = acc[0] * inv_count
        if want_var:
            std = jnp.sqrt(acc[1]) * inv_count
            z = step_noise(key, position, x.shape, x.dtype)
            x_next = x_next + noise_gate(opts, position, i) * std * z
        return x_next, None

    x, _ = jax.lax.scan(step, x_init, reverse_schedule(opts))
    return x


def dpmpp2m_update(sched: Schedule, x, x0, x0_prev, h_prev, i, first, last):
    """One DPM-Solver++(2M) step from respaced index i to i - 1 on the whole state (module
    docstring): (x_{t-1}, h). first: no history (first order); last: land on x0."""
    abar = sched.alphas_cumprod[i]
    abar_prev = sched.alphas_cumprod_prev[i]
    alpha_s, sigma_s = jnp.sqrt(abar_prev), jnp.sqrt(jnp.maximum(1.0 - abar_prev, 1e-20))
    sigma_t = jnp.sqrt(1.0 - abar)
    lam_t = jnp.log(jnp.sqrt(abar)) - jnp.log(sigma_t)
    h = jnp.log(alpha_s) - jnp.log(sigma_s) - lam_t
    r = h_prev / h
    second = (1.0 + 0.5 / r) * x0 - (0.5 / r) * x0_prev
    d = jnp.where(first, x0, second)
    x_next = (sigma_s / sigma_t) * x - alpha_s * jnp.expm1(-h) * d
    return jnp.where(last, x0, x_next), h


def sample_fused_dpmpp2m(model_fn: ModelFn, sched: Schedule, x_init, sparse, starts, weights,
                         counts, opts: StepOptions) -> jax.Array:
    """sample_fused for rule "dpmpp2m": the windows' x0 predictions fused per frame, then
    `dpmpp2m_update` on the state; the scan carries (x, previous x0, previous h)."""
    n_pad = starts.shape[0]
    n_chunks = _check_chunks(n_pad, opts.chunk)
    frame_idx = starts[:, None] + jnp.arange(opts.window, dtype=starts.dtype)  # (n_pad, W)
    idx_chunks = frame_idx.reshape(n_chunks, opts.chunk, opts.window)
    w_chunks = weights.astype(x_init.dtype).reshape(n_chunks, opts.chunk)
    covered = (counts > 0).astype(x_init.dtype)[:, None, None]
    taper, inv_count = _frame_weights(opts, weights, counts, frame_idx, x_init)
    positions, indices = reverse_schedule(opts)
    last_index = 1 if opts.final_estimate else 0

    def step(carry, pos_i):
        x, x0_prev, h_prev = carry
        position, i = pos_i
        t_orig = jnp.take(sched.timestep_map, i)

        def run_chunk(acc, chunk):
            idx, w = chunk
            x_w = x[idx]
            out = model_fn(x_w, _model_t(t_orig, opts), sparse[idx])
            eps, v = split_model_output(out, x_w.shape[-1], opts.learn_sigma)
            pmv = p_mean_variance(sched, x_w, i, eps, v, clip_x0=opts.clip_x0,
                                  predict=opts.predict)
            w4 = w[:, None, None, None] * taper[None, :, None, None]
            return acc.at[idx].add(pmv["pred_x0"] * w4), None

        def run_or_skip(acc, chunk):
            return jax.lax.cond(jnp.any(chunk[1] > 0), run_chunk, lambda a, _: (a, None),
                                acc, chunk)

        if n_chunks == 1:
            acc, _ = run_chunk(jnp.zeros_like(x), (idx_chunks[0], w_chunks[0]))
        else:
            acc, _ = jax.lax.scan(run_or_skip, jnp.zeros_like(x), (idx_chunks, w_chunks))
        x0 = acc * inv_count
        # first order on the first step (no history) and into the final index (the long
        # last log-SNR step of a t-uniform respacing makes the 2M extrapolation unstable)
        first = (position == 0) | (i == last_index + 1)
        x_next, h = dpmpp2m_update(sched, x, x0, x0_prev, h_prev, i, first, i == last_index)
        return (x_next * covered, x0, h), None

    carry = (x_init, jnp.zeros_like(x_init), jnp.ones((), x_init.dtype))
    (x, _, _), _ = jax.lax.scan(step, carry, (positions, indices))
    return x


def sample_independent(
    model_fn: ModelFn,
    sched: Schedule,
    x_init: jax.Array,
    sparse: jax.Array,
    starts: jax.Array,
    weights: jax.Array,
    counts: jax.Array,
    key: jax.Array,
    opts: StepOptions,
) -> jax.Array:
    """The paper's alternative (fusion="end"): windows sampled independently, each from the
    initial noise of its own frames, with its own step noise (fold_in(fold_in(key, p), w));
    their final samples averaged per frame once. Same arguments and result as sample_fused.
    Memory O(n W) = O(T W / stride)."""
    n_pad = starts.shape[0]
    n_chunks = _check_chunks(n_pad, opts.chunk)
    frame_idx = starts[:, None] + jnp.arange(opts.window, dtype=starts.dtype)  # (n_pad, W)
    xs = x_init[frame_idx].reshape((n_chunks, opts.chunk, opts.window) + x_init.shape[1:])
    sp = sparse[frame_idx].reshape((n_chunks, opts.chunk, opts.window) + sparse.shape[1:])
    win_ids = jnp.arange(n_pad, dtype=jnp.int32).reshape(n_chunks, opts.chunk)

    def step(state, pos_i):
        position, i = pos_i
        t_orig = jnp.take(sched.timestep_map, i)
        step_key = jax.random.fold_in(key, position)

        def run_chunk(_, chunk):
            x_w, s_w, ids = chunk
            out = model_fn(x_w, _model_t(t_orig, opts), s_w)
            mean, var = step_proposal(sched, x_w, i, out, opts)
            if opts.may_add_noise:
                keys = jax.vmap(jax.random.fold_in, (None, 0))(step_key, ids)
                z = jax.vmap(lambda k: jax.random.normal(k, x_w.shape[1:], x_w.dtype))(keys)
                mean = mean + noise_gate(opts, position, i) * jnp.sqrt(var) * z
            return None, mean

        if n_chunks == 1:
            _, new = run_chunk(None, (state[0], sp[0], win_ids[0]))
            return new[None], None
        _, new = jax.lax.scan(run_chunk, None, (state, sp, win_ids))
        return new, None

    xs, _ = jax.lax.scan(step, xs, reverse_schedule(opts))
    w = weights.astype(x_init.dtype)[:, None, None, None]
    total = (
        jnp.zeros_like(x_init)
        .at[frame_idx]
        .add(xs.reshape((n_pad, opts.window) + x_init.shape[1:]) * w)
    )
    return total * (1.0 / jnp.maximum(counts, 1.0)).astype(x_init.dtype)[:, None, None]


def run_sampler(
    model_fn, sched, x_init, sparse, starts, weights, counts, key, opts, *, fusion="step"
):
    """Dispatch on fusion ("step" | "taper" | "end"); see sample_fused."""
    if fusion == "taper":
        return sample_fused(model_fn, sched, x_init, sparse, starts, weights, counts, key,
                            dataclasses.replace(opts, taper=True))
    if fusion == "step":
        return sample_fused(model_fn, sched, x_init, sparse, starts, weights, counts, key, opts)
    if fusion == "end":
        if opts.rule == "dpmpp2m":
            raise ValueError('sampler "dpmpp2m" needs fusion="step"')
        return sample_independent(
            model_fn, sched, x_init, sparse, starts, weights, counts, key, opts
        )
    raise ValueError(f"fusion must be one of {FUSIONS}, got {fusion!r}")
