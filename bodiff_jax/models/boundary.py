"""The one split/merge boundary between NNX modules and the project's pure functions.

Each network (DiT, UNet, AvatarPoser) is an ``nnx.Module`` whose constructor is
``Module(config, *, rngs)`` with a frozen, hashable config. Everywhere else the project sees
plain nested dicts of float32 arrays (params) and pure functions of them:

- ``init(Module, config, key)``: build the module with ``nnx.Rngs(params=key)``, split off
  its state, return it as a pure dict (no NNX objects inside: Orbax, optax and ``jax.tree``
  see ordinary pytrees).
- ``merge(Module, config, params)``: check ``params`` against the config's shapes, then
  ``nnx.merge`` them with the cached graph for one call. Under ``jax.jit`` this happens at
  trace time only.
- ``param_shapes`` / ``num_params``: from ``nnx.eval_shape`` (nothing is allocated), cached
  per (Module, config).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

__all__ = ["check_params", "init", "merge", "num_params", "param_shapes"]


def init(module_cls: type[nnx.Module], config: Any, key: jax.Array) -> dict[str, Any]:
    """Fresh parameters of ``module_cls(config)`` as a plain nested dict of arrays."""
    model = module_cls(config, rngs=nnx.Rngs(params=key))
    _, state = nnx.split(model)
    return nnx.to_pure_dict(state)


@functools.cache
def _graph(module_cls: type[nnx.Module], config: Any):
    """(graphdef, nested dict of shape tuples), built once without allocating arrays."""
    abstract = nnx.eval_shape(lambda: module_cls(config, rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(abstract)
    shapes = jax.tree.map(lambda v: tuple(v.shape), nnx.to_pure_dict(state))
    return graphdef, shapes


def param_shapes(module_cls: type[nnx.Module], config: Any) -> dict[str, Any]:
    """The nested dict of parameter shapes (tuples) of ``module_cls(config)``."""
    return _graph(module_cls, config)[1]


def num_params(module_cls: type[nnx.Module], config: Any) -> int:
    """The number of parameters of ``module_cls(config)``."""
    return sum(math.prod(shape) for _, shape in _flatten(param_shapes(module_cls, config)))


def _flatten(tree: dict, prefix: str = "", leaf=lambda v: v) -> Iterator[tuple[str, Any]]:
    """("a/b/kernel", leaf(value)) for every leaf of a nested dict."""
    for k, v in tree.items():
        path = f"{prefix}/{k}" if prefix else str(k)
        if isinstance(v, dict):
            yield from _flatten(v, path, leaf)
        else:
            yield path, leaf(v)


def check_params(params: Any, module_cls: type[nnx.Module], config: Any) -> None:
    """ValueError naming the first missing / unexpected key or wrong shape, if any."""
    expected = dict(_flatten(param_shapes(module_cls, config)))
    try:
        got = dict(_flatten(params, leaf=lambda v: tuple(jnp.shape(v))))
    except (AttributeError, TypeError, ValueError) as err:
        raise ValueError(f"params must be a nested dict of arrays: {err}") from None
    missing = sorted(set(expected) - set(got))
    extra = sorted(set(got) - set(expected))
    if missing or extra:
        raise ValueError(
            f"params do not match the structure of {config}: missing {missing[:5]}, "
            f"unexpected {extra[:5]}"
        )
    for path, shape in expected.items():
        if got[path] != shape:
            raise ValueError(
                f"params[{path!r}] has shape {got[path]}, expected {shape} for {config}"
            )


def merge(module_cls: type[nnx.Module], config: Any, params: Any) -> nnx.Module:
    """The module of ``config`` holding ``params`` (checked first), for one call."""
    check_params(params, module_cls, config)
    return nnx.merge(_graph(module_cls, config)[0], params)
