"""The networks behind one functional boundary, and the one table of models (`MODELS`).

From outside this package a network is `(params, config)`: params is a plain nested dict of
arrays (a pytree, safe to jit, checkpoint, shard, average); config is a frozen, hashable
dataclass (a static jit argument) whose type selects the model. The NNX modules are merged
from a cached graph definition inside `denoise` / `regress`, so under `jax.jit` that costs
only trace time.

    config = DiTConfig.official()
    params = init_params(jax.random.key(0), config)
    out = jax.jit(denoise, static_argnums=1)(params, config, x_t, t, sparse)  # (B, W, 22, 12)

`MODELS` maps each config type to its `ModelSpec`: init, apply, kind ("denoiser": apply is
(params, config, x_t, t, sparse) -> eps | v; "regressor": apply is (params, config, sparse)
-> local 6D), the display name, and for denoisers the sampler's fast path. A new model is a
module here and one row in this table; the model modules import nothing from this file, the
configuration or the trainer.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import chex
import jax
import jax.numpy as jnp

from bodiff_jax.models import dit_fast
from bodiff_jax.models.avatarposer import AvatarPoserConfig, avatarposer_apply, init_avatarposer
from bodiff_jax.models.dit import DiTConfig, apply_dit, init_dit
from bodiff_jax.models.unet import UNetConfig, apply_unet, init_unet

__all__ = [
    "MODELS",
    "AvatarPoserConfig",
    "DenoiseApply",
    "DiTConfig",
    "ModelSpec",
    "UNetConfig",
    "count_params",
    "denoise",
    "display_name",
    "init_params",
    "is_denoiser",
    "model_spec",
    "regress",
    "sampler_apply",
]

Kind = Literal["denoiser", "regressor"]


class ModelSpec(NamedTuple):
    """One row of the model table.

    init(key, config) -> params; apply: see `kind`; name(config) -> the display name used in
    tables and reports; fast_apply(config, compute_dtype) -> a sampler apply_fn (denoisers
    with an inference-optimized path; None: `DenoiseApply`).
    """

    init: Callable[[jax.Array, Any], dict]
    apply: Callable[..., jax.Array]
    kind: Kind
    name: Callable[[Any], str]
    fast_apply: Callable[[Any, str], Any] | None = None


def _avatarposer_name(config: AvatarPoserConfig) -> str:
    return f"AvatarPoser ({'sequence' if config.predict == 'sequence' else 'single frame'})"


MODELS: dict[type, ModelSpec] = {
    DiTConfig: ModelSpec(init=init_dit, apply=apply_dit, kind="denoiser",
                         name=lambda config: "BoDiffusion", fast_apply=dit_fast.FastDiTApply),
    UNetConfig: ModelSpec(init=init_unet, apply=apply_unet, kind="denoiser",
                          name=lambda config: "BoDiffusion-UNet"),
    AvatarPoserConfig: ModelSpec(init=init_avatarposer, apply=avatarposer_apply,
                                 kind="regressor", name=_avatarposer_name),
}


def model_spec(config) -> ModelSpec:
    """The table row of `config` (a model config instance); ValueError for an unknown type."""
    try:
        return MODELS[type(config)]
    except KeyError:
        known = ", ".join(sorted(t.__name__ for t in MODELS))
        raise ValueError(f"no model for config type {type(config).__name__}; known: {known}"
                         ) from None


def is_denoiser(config) -> bool:
    """True for diffusion denoisers (DiT, UNet), False for regressors (AvatarPoser)."""
    return model_spec(config).kind == "denoiser"


def display_name(config) -> str:
    """"BoDiffusion", "BoDiffusion-UNet", "AvatarPoser (single frame)", ..."""
    return model_spec(config).name(config)


def init_params(key: jax.Array, config) -> dict[str, Any]:
    """Fresh parameters for `config`: a nested dict of float32 arrays."""
    return model_spec(config).init(key, config)


def _spec_of_kind(config, kind: Kind) -> ModelSpec:
    spec = model_spec(config)
    if spec.kind != kind:
        other = "regress(params, config, sparse)" if kind == "denoiser" else (
            "denoise(params, config, x_t, t, sparse)")
        raise ValueError(f"{type(config).__name__} is a {spec.kind}, not a {kind}: use "
                         f"bodiff_jax.models.{other}")
    return spec


def denoise(params, config, x_t: jax.Array, t: jax.Array, sparse: jax.Array) -> jax.Array:
    """The denoiser named by `config`: x_t (B, W, 22, 6), t (B,) int (or () shared by the batch),
    sparse (B, W, 54) -> (B, W, 22, 12) (channels 0-5 eps, 6-11 v; 6 channels without
    learn_sigma). Pure; jit with `config` static. A shared scalar t computes the timestep
    conditioning once for the whole batch (the sampler's case)."""
    out = _spec_of_kind(config, "denoiser").apply(params, config, x_t, t, sparse)
    chex.assert_rank(out, 4)  # every denoiser of the table: (B, W, J, channels)
    chex.assert_equal_shape_prefix([out, x_t], 3)
    return out


def regress(params, config, sparse: jax.Array) -> jax.Array:
    """The regressor named by `config`: sparse (B, W, 54) -> local 6D (B, 22, 6) (the last
    frame) or (B, W, 22, 6) (every frame). Pure; jit with `config` static."""
    out = _spec_of_kind(config, "regressor").apply(params, config, sparse)
    chex.assert_rank(out, {3, 4})  # (B, J, F) the last frame, or (B, W, J, F) every frame
    chex.assert_equal(out.shape[0], jnp.shape(sparse)[0])
    return out


def count_params(params) -> int:
    """Total number of scalars in a params pytree (arrays or ShapeDtypeStructs)."""
    return sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(params))


@dataclasses.dataclass(frozen=True)
class DenoiseApply:
    """Hashable sampler `apply_fn` for `denoise` with a fixed (hashable) model config (the
    reference path: every call runs the whole network from the raw sparse signal)."""

    config: Any
    shared_t = True  # takes one () timestep for the whole batch

    def __call__(self, params, x_t, t, sparse):
        return denoise(params, self.config, x_t, t, sparse)


def sampler_apply(config, *, fast: bool = True, compute_dtype: str = "float32"):
    """The apply_fn(params, x_t, t, sparse) a sampler uses for the denoiser `config`: its
    inference-optimized path when it has one and `fast` (the DiT: dit_fast.FastDiTApply),
    else `DenoiseApply`. compute_dtype "bfloat16" needs the fast path."""
    spec = _spec_of_kind(config, "denoiser")
    if fast and spec.fast_apply is not None:
        return spec.fast_apply(config, compute_dtype)
    if compute_dtype != "float32":
        raise ValueError(
            f"compute_dtype={compute_dtype!r} needs the fast DiT path (fast=True and a "
            f"DiTConfig), got fast={fast} with {type(config).__name__}"
        )
    return DenoiseApply(config)
