"""Noise schedules and timestep respacing for Gaussian diffusion (docs/REFERENCE.md section 7, section 9).

Every table is computed in float64 NumPy and cast once to the requested dtype (float32 by
default), so that long products such as `alphas_cumprod` keep their precision.

Conventions (improved-diffusion's):
- t (or i) indexes the schedule's own steps, 0 .. len(betas) - 1. For a respaced schedule
  `timestep_map[i]` is the ORIGINAL timestep (0 .. 999) that the network must be given.
- `alphas_cumprod_prev[0] = 1`, and `posterior_log_variance_clipped[0]` is the log of the
  posterior variance at t = 1 (the true one is 0 at t = 0).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

SCHEDULES = ("linear", "cosine")
PREDICTIONS = ("eps", "x0", "v")


@dataclasses.dataclass(frozen=True, kw_only=True)
class DiffusionConfig:
    """The diffusion process and the weights of the loss terms.

    num_timesteps: length T of the forward process (1000 in the official model).
    schedule: "linear" (official: 1e-4 .. 0.02, times 1000 / T) or "cosine" (improved DDPM).
    mse_weight, vb_weight: loss = mse_weight * mse + vb_weight * vb (see losses.py).
    learn_sigma: the network's channels 6-11 interpolate the log variance (official: True).
    predict: what channels 0-5 of the network predict: "eps" (official, the noise) or "x0"
        (the clean motion, as MDM / AGRoL do). x0 prediction gives usable samples after far
        fewer training steps, which is what a few-minute CPU run needs: with eps, the x0
        estimate at large t is (x_t - sqrt(1 - abar) eps_hat) / sqrt(abar) and amplifies the
        eps error by 1 / sqrt(abar_999) ~ 156. Official weights need "eps".
    fusion: how the sampler joins overlapping windows by default for this model: "step"
        (official: the plain per-step mean), "taper" (a Hann-weighted per-step mean, no seams
        where windows begin and end) or "end" (windows sampled apart, averaged at the end).
        Stored with the checkpoint; a sampling call may override it.
    velocity_weight: x0 prediction: the weight of the loss on the predicted frame-to-frame
        differences (losses.training_losses; 0 = off, the official loss).
    """

    num_timesteps: int = 1000
    schedule: str = "linear"
    mse_weight: float = 1.0
    vb_weight: float = 1.0
    learn_sigma: bool = True
    predict: str = "eps"
    fusion: str = "step"
    velocity_weight: float = 0.0

    def __post_init__(self):
        if self.fusion not in ("step", "taper", "end"):
            raise ValueError(
                f"DiffusionConfig.fusion must be step, taper or end, got {self.fusion!r}")
        if self.predict not in PREDICTIONS:
            raise ValueError(
                f"DiffusionConfig.predict must be one of {PREDICTIONS}, got {self.predict!r}"
            )
        if self.schedule not in SCHEDULES:
            raise ValueError(
                f"DiffusionConfig.schedule must be one of {SCHEDULES}, got {self.schedule!r}"
            )
        if self.num_timesteps < 2:
            raise ValueError(
                f"DiffusionConfig.num_timesteps must be >= 2, got {self.num_timesteps}"
            )


class Schedule(NamedTuple):
    """Per-step diffusion tables, each (S,) for a schedule of S steps."""

    betas: jax.Array  # (S,) beta_t
    alphas_cumprod: jax.Array  # (S,) abar_t = prod_{s<=t} (1 - beta_s)
    alphas_cumprod_prev: jax.Array  # (S,) abar_{t-1}, with abar_{-1} = 1
    sqrt_alphas_cumprod: jax.Array  # (S,)
    sqrt_one_minus_alphas_cumprod: jax.Array  # (S,)
    sqrt_recip_alphas_cumprod: jax.Array  # (S,) 1 / sqrt(abar_t)
    sqrt_recipm1_alphas_cumprod: jax.Array  # (S,) sqrt(1 / abar_t - 1)
    posterior_variance: jax.Array  # (S,) beta_tilde_t = beta_t (1 - abar_{t-1}) / (1 - abar_t)
    posterior_log_variance_clipped: jax.Array  # (S,) log beta_tilde, [0] replaced by [1]
    posterior_mean_coef1: jax.Array  # (S,) coefficient of x0 in the posterior mean
    posterior_mean_coef2: jax.Array  # (S,) coefficient of x_t in the posterior mean
    log_betas: jax.Array  # (S,) log beta_t (the upper end of the learned variance range)
    timestep_map: jax.Array  # (S,) int32, the original timestep the network sees

    @property
    def num_steps(self) -> int:
        return int(self.betas.shape[0])


# --------------------------------------------------------------------------- base betas


def linear_betas(num_timesteps: int) -> np.ndarray:
    """(T,) float64 linear betas of DDPM, 1e-4 .. 0.02 scaled by 1000 / T."""
    scale = 1000.0 / num_timesteps
    return np.linspace(scale * 1e-4, scale * 0.02, num_timesteps, dtype=np.float64)


def cosine_betas(num_timesteps: int, max_beta: float = 0.999) -> np.ndarray:
    """(T,) float64 betas of improved DDPM's cosine schedule (s = 0.008, clipped at 0.999)."""

    def alpha_bar(u):
        return math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [
        min(1.0 - alpha_bar((i + 1) / num_timesteps) / alpha_bar(i / num_timesteps), max_beta)
        for i in range(num_timesteps)
    ]
    return np.asarray(betas, dtype=np.float64)


@functools.lru_cache(maxsize=32)
def _base_betas(num_timesteps: int, schedule: str) -> np.ndarray:
    if schedule == "linear":
        return linear_betas(num_timesteps)
    if schedule == "cosine":
        return cosine_betas(num_timesteps)
    raise ValueError(f"unknown schedule {schedule!r}; expected one of {SCHEDULES}")


def base_betas(config: DiffusionConfig) -> np.ndarray:
    """(T,) float64 betas of the un-respaced process `config` describes (a copy)."""
    return _base_betas(config.num_timesteps, config.schedule).copy()


# --------------------------------------------------------------------------- tables


def schedule_tables(betas: np.ndarray, timestep_map: np.ndarray | None = None) -> dict:
    """All Schedule tables as float64 NumPy arrays, from (S,) betas in (0, 1]."""
    betas = np.asarray(betas, dtype=np.float64)
    if betas.ndim != 1 or betas.size < 2 or not np.all((betas > 0) & (betas <= 1)):
        raise ValueError(
            f"betas must be a 1-D array of >= 2 values in (0, 1], got shape {betas.shape}"
        )
    alphas = 1.0 - betas
    abar = np.cumprod(alphas)
    abar_prev = np.append(1.0, abar[:-1])
    post_var = betas * (1.0 - abar_prev) / (1.0 - abar)
    if timestep_map is None:
        timestep_map = np.arange(betas.size)
    return {
        "betas": betas,
        "alphas_cumprod": abar,
        "alphas_cumprod_prev": abar_prev,
        "sqrt_alphas_cumprod": np.sqrt(abar),
        "sqrt_one_minus_alphas_cumprod": np.sqrt(1.0 - abar),
        "sqrt_recip_alphas_cumprod": np.sqrt(1.0 / abar),
        "sqrt_recipm1_alphas_cumprod": np.sqrt(1.0 / abar - 1.0),
        "posterior_variance": post_var,
        # beta_tilde_0 = 0: its log is clipped to the value at t = 1 (improved-diffusion).
        "posterior_log_variance_clipped": np.log(np.append(post_var[1], post_var[1:])),
        "posterior_mean_coef1": betas * np.sqrt(abar_prev) / (1.0 - abar),
        "posterior_mean_coef2": (1.0 - abar_prev) * np.sqrt(alphas) / (1.0 - abar),
        "log_betas": np.log(betas),
        "timestep_map": np.asarray(timestep_map, dtype=np.int64),
    }


def schedule_from_betas(betas, timestep_map=None, *, dtype=jnp.float32) -> Schedule:
    """A Schedule from (S,) betas (float64 maths, one cast to `dtype`)."""
    tables = schedule_tables(betas, timestep_map)
    return Schedule(
        **{
            name: jnp.asarray(val, dtype=jnp.int32 if name == "timestep_map" else dtype)
            for name, val in tables.items()
        }
    )


def make_schedule(config: DiffusionConfig, *, dtype=jnp.float32) -> Schedule:
    """The full (un-respaced) schedule of `config`: (T,) tables, timestep_map = arange(T)."""
    return schedule_from_betas(base_betas(config), dtype=dtype)


# --------------------------------------------------------------------------- respacing


def space_timesteps(num_timesteps: int, spec: str | list[int] | tuple[int, ...]) -> list[int]:
    """The sorted original timesteps kept by a respacing `spec` (improved-diffusion's rule).

    spec "ddimN": the evenly strided set range(0, T, k) for the smallest integer stride k
        that gives exactly N steps (T = 1000, "ddim50" -> 0, 20, ..., 980).
    spec "a,b,c" (or a sequence of ints): the T steps are cut into len(spec) near-equal
        sections (the first T % len(spec) one step longer) and section i is strided to
        spec[i] steps with a fractional stride, both ends included, rounded
        (Python's round: halves to even).
    """
    if isinstance(spec, str):
        spec = spec.strip()
        if spec.startswith("ddim"):
            try:
                desired = int(spec[len("ddim") :])
            except ValueError:
                raise ValueError(f"bad respacing spec {spec!r}: expected 'ddimN'") from None
            for stride in range(1, num_timesteps):
                if len(range(0, num_timesteps, stride)) == desired:
                    return list(range(0, num_timesteps, stride))
            raise ValueError(
                f"respacing {spec!r}: cannot make exactly {desired} steps out of "
                f"{num_timesteps} with an integer stride"
            )
        try:
            counts = [int(x) for x in spec.split(",")]
        except ValueError:
            raise ValueError(f"bad respacing spec {spec!r}: expected 'ddimN' or 'a,b,c'") from None
    else:
        counts = [int(x) for x in spec]
    if not counts or any(c < 1 for c in counts):
        raise ValueError(f"respacing section counts must be positive, got {counts}")
    size_per, extra = divmod(num_timesteps, len(counts))
    start, steps = 0, []
    for i, count in enumerate(counts):
        size = size_per + (1 if i < extra else 0)
        if size < count:
            raise ValueError(f"respacing: cannot divide a section of {size} steps into {count}")
        frac_stride = 1.0 if count <= 1 else (size - 1) / (count - 1)
        cur = 0.0
        for _ in range(count):
            steps.append(start + round(cur))
            cur += frac_stride
        start += size
    return sorted(set(steps))


def respaced_betas(alphas_cumprod: np.ndarray, timesteps) -> tuple[np.ndarray, np.ndarray]:
    """(betas', timestep_map) with beta'_i = 1 - abar_{t_i} / abar_{t_{i-1}} (abar_{t_-1} = 1)."""
    abar = np.asarray(alphas_cumprod, dtype=np.float64)
    kept = np.asarray(sorted({int(t) for t in timesteps}), dtype=np.int64)
    if kept.size < 2 or kept[0] < 0 or kept[-1] >= abar.size:
        raise ValueError(
            f"respacing needs >= 2 timesteps in [0, {abar.size}), got {kept.size} "
            f"in [{kept.min() if kept.size else '-'}, {kept.max() if kept.size else '-'}]"
        )
    abar_kept = abar[kept]
    prev = np.append(1.0, abar_kept[:-1])
    return 1.0 - abar_kept / prev, kept


def respace(base: DiffusionConfig | Schedule, timesteps, *, dtype=jnp.float32) -> Schedule:
    """The schedule that keeps only `timesteps` (a spec string or a list of original steps).

    `base` is a DiffusionConfig (exact: float64 from the base betas) or a Schedule (its
    alphas_cumprod, already rounded to its dtype, is used; its own timestep_map composes).
    The respaced abar equals the base abar at the kept steps.
    """
    if isinstance(base, DiffusionConfig):
        abar = np.cumprod(1.0 - base_betas(base))
        base_map = np.arange(abar.size)
    elif isinstance(base, Schedule):
        abar = np.asarray(base.alphas_cumprod, dtype=np.float64)
        base_map = np.asarray(base.timestep_map)
    else:
        raise TypeError(f"respace: base must be a DiffusionConfig or a Schedule, got {type(base)}")
    if isinstance(timesteps, str):
        timesteps = space_timesteps(abar.size, timesteps)
    betas, kept = respaced_betas(abar, timesteps)
    return schedule_from_betas(betas, base_map[kept], dtype=dtype)


def sampling_schedule(config: DiffusionConfig, steps: int, *, dtype=jnp.float32) -> Schedule:
    """The schedule the samplers use for `steps` steps: "ddim{steps}" (the official test
    script's respacing); where no integer stride gives exactly `steps`, the single-section
    spacing str(steps) (both ends included). steps >= num_timesteps gives the full schedule."""
    if steps < 2:
        raise ValueError(f"steps must be >= 2, got {steps}")
    if steps >= config.num_timesteps:
        return make_schedule(config, dtype=dtype)
    try:
        kept = space_timesteps(config.num_timesteps, f"ddim{steps}")
    except ValueError:
        kept = space_timesteps(config.num_timesteps, str(steps))
    return respace(config, kept, dtype=dtype)
