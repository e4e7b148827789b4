"""models/boundary.py: the one NNX split/merge boundary, for all three networks."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from bodiff_jax.models import boundary
from bodiff_jax.models.avatarposer import AvatarPoser, AvatarPoserConfig
from bodiff_jax.models.dit import DiT, DiTConfig, apply_dit
from bodiff_jax.models.unet import UNet, UNetConfig

NETWORKS = [(DiT, DiTConfig.tiny()), (UNet, UNetConfig.tiny()), (AvatarPoser, AvatarPoserConfig.tiny())]


def _leaves_with_paths(tree, prefix=""):
    for k, v in tree.items():
        path = f"{prefix}/{k}" if prefix else k
        if isinstance(v, dict):
            yield from _leaves_with_paths(v, path)
        else:
            yield path, v


@pytest.mark.parametrize(("module_cls", "config"), NETWORKS, ids=lambda x: getattr(x, "__name__", ""))
def test_init_gives_a_pure_dict_whose_shapes_and_count_match(module_cls, config):
    params = boundary.init(module_cls, config, jax.random.key(0))
    leaves = dict(_leaves_with_paths(params))
    assert leaves and all(isinstance(v, jax.Array) for v in leaves.values())  # no NNX objects
    assert all(v.dtype == jnp.float32 for v in leaves.values())
    shapes = dict(_leaves_with_paths(boundary.param_shapes(module_cls, config)))
    assert {k: tuple(v.shape) for k, v in leaves.items()} == shapes
    assert boundary.num_params(module_cls, config) == sum(math.prod(s) for s in shapes.values())
    boundary.check_params(params, module_cls, config)  # its own init passes


def test_init_is_a_function_of_the_key():
    a = boundary.init(DiT, DiTConfig.tiny(), jax.random.key(1))
    b = boundary.init(DiT, DiTConfig.tiny(), jax.random.key(1))
    c = boundary.init(DiT, DiTConfig.tiny(), jax.random.key(2))
    same = jax.tree.map(lambda x, y: bool(jnp.array_equal(x, y)), a, b)
    assert all(jax.tree.leaves(same))
    differ = jax.tree.map(lambda x, y: bool(jnp.array_equal(x, y)), a, c)
    assert not all(jax.tree.leaves(differ))


def test_check_params_names_the_missing_key_and_the_wrong_shape():
    cfg = DiTConfig.tiny()
    params = boundary.init(DiT, cfg, jax.random.key(0))
    first = next(iter(_leaves_with_paths(params)))[0]
    top, *rest = first.split("/")
    pruned = {k: v for k, v in params.items() if k != top}
    with pytest.raises(ValueError, match=f"missing .*{top}"):
        boundary.check_params(pruned, DiT, cfg)
    with pytest.raises(ValueError, match="unexpected .*'extra'"):
        boundary.check_params({**params, "extra": jnp.zeros(3)}, DiT, cfg)
    bad = jax.tree.map(lambda x: x, params)
    node = bad
    for k in [top, *rest][:-1]:
        node = node[k]
    node[first.split("/")[-1]] = jnp.zeros((1, 2, 3))
    with pytest.raises(ValueError, match=rf"params\['{first}'\] has shape \(1, 2, 3\)"):
        boundary.check_params(bad, DiT, cfg)
    with pytest.raises(ValueError, match="nested dict of arrays"):
        boundary.check_params([1, 2], DiT, cfg)


def test_merge_gives_the_module_that_apply_runs():
    cfg = DiTConfig.tiny()
    params = boundary.init(DiT, cfg, jax.random.key(0))
    model = boundary.merge(DiT, cfg, params)
    assert isinstance(model, nnx.Module)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((2, cfg.window, cfg.num_joints, cfg.feats)), jnp.float32)
    s = jnp.asarray(rng.standard_normal((2, cfg.window, cfg.cond_dim)), jnp.float32)
    t = jnp.asarray([3, 700])
    np.testing.assert_array_equal(np.asarray(model(x, t, s)), np.asarray(apply_dit(params, cfg, x, t, s)))
