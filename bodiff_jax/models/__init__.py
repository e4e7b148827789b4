"""Denoisers behind one functional boundary: `init_params`, `denoise`, `count_params`.

From outside this package a network is `(params, config)`: params is a plain nested dict of
arrays (a pytree, safe to jit, checkpoint, shard, average); config is a frozen, hashable
dataclass (a static jit argument) whose type selects the backbone. The NNX modules are merged
from a cached graph definition inside `denoise`, so under `jax.jit` that costs only trace time.

    config = DiTConfig.official()
    params = init_params(jax.random.key(0), config)
    out = jax.jit(denoise, static_argnums=1)(params, config, x_t, t, sparse)  # (B, W, 22, 12)

New backbones (UNet, AvatarPoser) call `register_backbone(ConfigType, init=..., apply=...)` at
the bottom of their module `bodiff_jax/models/<backbone>.py`; a config whose `backbone` field
names that module gets it imported on first use, so this file needs no edit.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax

from bodiff_jax.models.dit import DiTConfig, apply_dit, init_dit


class Backbone(NamedTuple):
    """init(key, config) -> params; apply(params, config, x_t, t, sparse) -> output."""

    init: Callable[[jax.Array, Any], dict]
    apply: Callable[..., jax.Array]


_BACKBONES: dict[type, Backbone] = {}


def register_backbone(config_type: type, *, init: Callable, apply: Callable) -> None:
    """Make `init_params` / `denoise` dispatch configs of `config_type` to these functions."""
    _BACKBONES[config_type] = Backbone(init=init, apply=apply)


def _backbone(config) -> Backbone:
    if type(config) not in _BACKBONES:
        # A config naming `backbone="unet"` is served by bodiff_jax.models.unet, which
        # registers itself when imported; import it on first use.
        name = getattr(config, "backbone", None)
        if isinstance(name, str) and name.isidentifier():
            try:
                importlib.import_module(f"bodiff_jax.models.{name}")
            except ModuleNotFoundError as err:
                if err.name != f"bodiff_jax.models.{name}":
                    raise  # the module exists but one of its imports is missing
    try:
        return _BACKBONES[type(config)]
    except KeyError:
        known = ", ".join(sorted(t.__name__ for t in _BACKBONES))
        raise ValueError(
            f"no denoiser registered for {type(config).__name__}; known: {known}"
        ) from None


def init_params(key: jax.Array, config) -> dict[str, Any]:
    """Fresh parameters for `config`: a nested dict of float32 arrays."""
    return _backbone(config).init(key, config)


def denoise(params, config, x_t: jax.Array, t: jax.Array, sparse: jax.Array) -> jax.Array:
    """The denoiser named by `config`: x_t (B, W, 22, 6), t (B,) int (or () shared by the batch),
    sparse (B, W, 54) -> (B, W, 22, 12) (channels 0-5 eps, 6-11 v; 6 channels without
    learn_sigma). Pure; jit with `config` static. A shared scalar t computes the timestep
    conditioning once for the whole batch (the sampler's case)."""
    return _backbone(config).apply(params, config, x_t, t, sparse)


def count_params(params) -> int:
    """Total number of scalars in a params pytree (arrays or ShapeDtypeStructs)."""
    return sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(params))


register_backbone(DiTConfig, init=init_dit, apply=apply_dit)

__all__ = [
    "Backbone",
    "DiTConfig",
    "count_params",
    "denoise",
    "init_params",
    "register_backbone",
]

# The baselines register themselves (backbone, trainer loss, config type) when imported, so a
# checkpoint's config round-trips in a fresh process.
from bodiff_jax.models.avatarposer import AvatarPoserConfig
from bodiff_jax.models.unet import UNetConfig

__all__ += ["AvatarPoserConfig", "UNetConfig"]
