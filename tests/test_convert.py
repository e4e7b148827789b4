"""Official state dict <-> params: names, shapes, errors, round trips, and the forward pass
against an independent NumPy implementation of docs/REFERENCE.md section 6 (tests/reference_numpy_dit.py)."""

from __future__ import annotations

import dataclasses
import re
import sys
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_numpy_dit import official_forward

from bodiff_jax.io import convert, fileio
from bodiff_jax.models import DiTConfig, count_params, denoise, init_params
from bodiff_jax.models.layers import sincos_pos_embed

# Names and shapes of the official checkpoint's state dict (one "name (shape)" a line).
STATE_DICT_TXT = Path(__file__).parent / "data" / "official_dit_state_dict.txt"
OFFICIAL_PARAMS = 21_942_270

_denoise = jax.jit(denoise, static_argnums=1)


def _official_names_and_shapes() -> dict[str, tuple[int, ...]]:
    """The official state dict's names and shapes: from the shared listing when it exists,
    else from our own map (the listing check below is then skipped)."""
    if not STATE_DICT_TXT.is_file():
        return convert.official_shapes(DiTConfig.official())
    out = {}
    for line in STATE_DICT_TXT.read_text().splitlines():
        if line.strip():
            name, shape = re.fullmatch(r"(\S+) \(([\d, ]*)\)", line.strip()).groups()
            out[name] = tuple(int(s) for s in shape.split(",") if s.strip())
    return out


def _random_state_dict(shapes, seed=0):
    """Random tensors with PyTorch-like scales: weights U(+-1/sqrt(in)), biases U(+-0.1),
    pos_embed the zero buffer of the official model."""
    rng = np.random.default_rng(seed)
    state = {}
    for name, shape in shapes.items():
        if name == "pos_embed":
            state[name] = np.zeros(shape, np.float32)
        elif len(shape) == 2:
            bound = 1.0 / np.sqrt(shape[1])
            state[name] = rng.uniform(-bound, bound, shape).astype(np.float32)
        else:
            state[name] = rng.uniform(-0.1, 0.1, shape).astype(np.float32)
    return state


def _inputs(b, w, seed=1):
    rng = np.random.default_rng(seed)
    x_t = rng.standard_normal((b, w, 22, 6)).astype(np.float32)
    sparse = rng.standard_normal((b, w, 54)).astype(np.float32)
    t = rng.integers(0, 1000, size=(b,)).astype(np.int32)
    return x_t, t, sparse


def _compare_with_reference(state, params, config, b, w, *, heads):
    x_t, t, sparse = _inputs(b, w)
    with jax.default_matmul_precision("highest"):  # TF32 would dominate the error on GPUs
        ours = np.asarray(_denoise(params, config, jnp.asarray(x_t), jnp.asarray(t), sparse))
    ref = official_forward(state, x_t.transpose(0, 3, 1, 2), t, sparse, heads=heads)
    ref = ref.transpose(0, 2, 3, 1)  # official (B, 12, W, 22) -> ours (B, W, 22, 12)
    assert ours.shape == ref.shape == (b, w, 22, 12)
    # float32 against float64 through up to 12 residual blocks, outputs of size ~0.7: the
    # measured worst error is 3e-7 (official size); 1e-5 leaves 30x room for other CPUs'
    # summation orders, while a layout mistake (flatten order, q|k|v split, adaLN chunk
    # order, a transposed weight) moves outputs by 1e-3 or more (checked by hand).
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)


def test_official_names_and_shapes_match_listing():
    listing = _official_names_and_shapes()
    ours = convert.official_shapes(DiTConfig.official())
    assert ours == listing
    # Every tensor but the frozen pos_embed buffer is a parameter.
    n = sum(int(np.prod(s)) for k, s in listing.items() if k != "pos_embed")
    assert n == OFFICIAL_PARAMS


def test_official_size_forward_matches_numpy():
    state = _random_state_dict(_official_names_and_shapes())
    params, config = convert.load_official_weights(state)
    assert config == DiTConfig.official()
    assert count_params(params) == OFFICIAL_PARAMS
    _compare_with_reference(state, params, config, b=2, w=41, heads=6)


def test_tiny_depth_variant_matches_numpy_at_two_window_sizes():
    shapes = {
        k: s for k, s in _official_names_and_shapes().items()
        if not (m := re.match(r"blocks\.(\d+)\.", k)) or int(m.group(1)) < 2
    }  # fmt: skip
    state = _random_state_dict(shapes, seed=3)
    params, config = convert.load_official_weights(state)
    assert config == dataclasses.replace(DiTConfig.official(), depth=2)
    _compare_with_reference(state, params, config, b=2, w=41, heads=6)
    _compare_with_reference(state, params, config, b=1, w=23, heads=6)  # zero pos: any W


def test_paper_variant_matches_numpy():
    config = DiTConfig(
        width=64, depth=2, heads=4, mlp_ratio=4.0, pos_embed="sincos", final_layer="adaln"
    )
    shapes = convert.official_shapes(config)
    assert "final_layer.adaLN_modulation.1.weight" in shapes
    state = _random_state_dict(shapes, seed=4)
    state["pos_embed"] = sincos_pos_embed(41, 64)[None]
    params, got = convert.load_official_weights(state, config=config)
    assert got == config
    inferred = convert.infer_config(state, heads=4)
    assert (inferred.pos_embed, inferred.final_layer, inferred.mlp_ratio) == (
        "sincos",
        "adaln",
        4.0,
    )
    _compare_with_reference(state, params, config, b=2, w=41, heads=4)


def test_round_trip_export_load(tmp_path):
    config = DiTConfig.tiny()
    params = init_params(jax.random.key(0), config)
    state = convert.export_official_state_dict(params, config)
    assert {k: v.shape for k, v in state.items()} == convert.official_shapes(config)
    back, got = convert.load_official_weights(state, config=config)
    assert got == config
    chex.assert_trees_all_equal(back, params)  # a transpose is exact
    # Through an .npz file, with the config read off the shapes (tiny has 4 heads, not 64 / 64).
    path = fileio.write_npz(tmp_path / "tiny.npz", convert.export_official_state_dict(params))
    back2, got2 = convert.load_official_weights(path)
    assert got2 == dataclasses.replace(config, heads=1)
    chex.assert_trees_all_equal(back2, params)
    assert not list(tmp_path.glob("*.tmp*"))


def _tiny_state():
    return _random_state_dict(convert.official_shapes(DiTConfig.tiny()), seed=5)


def test_missing_tensor_names_it_and_its_shape():
    state = _tiny_state()
    del state["blocks.1.attn.qkv.bias"]
    with pytest.raises(
        ValueError, match=r"'blocks\.1\.attn\.qkv\.bias' \(expected shape \(192,\)\)"
    ):
        convert.load_official_weights(state, config=DiTConfig.tiny())


def test_misshaped_tensor_names_both_shapes():
    state = _tiny_state()
    state["blocks.0.mlp.fc1.weight"] = np.zeros((64, 60), np.float32)
    with pytest.raises(ValueError, match=r"'blocks\.0\.mlp\.fc1\.weight'.*\(64, 64\).*\(64, 60\)"):
        convert.load_official_weights(state, config=DiTConfig.tiny())
    # Without a config the width comes from the input projection, so the same check fires.
    state = _random_state_dict(_official_names_and_shapes())
    state["out.featsFinal.weight"] = np.zeros((12, 25), np.float32)
    with pytest.raises(ValueError, match=r"'out\.featsFinal\.weight'.*\(12, 24\).*\(12, 25\)"):
        convert.load_official_weights(state)


def test_extra_tensors_reported_unless_not_strict():
    state = _tiny_state()
    state["ema_decay.weight"] = np.zeros((2, 2), np.float32)
    with pytest.raises(ValueError, match="unexpected tensor.*ema_decay.weight"):
        convert.load_official_weights(state, config=DiTConfig.tiny())
    convert.load_official_weights(state, config=DiTConfig.tiny(), strict=False)


def test_wrapped_checkpoint_and_module_prefix():
    state = {f"module.{k}": v for k, v in _tiny_state().items()}
    params, _ = convert.load_official_weights({"model": state, "step": 3}, config=DiTConfig.tiny())
    assert count_params(params) == count_params(
        jax.eval_shape(lambda k: init_params(k, DiTConfig.tiny()), jax.random.key(0))
    )


def test_learned_pos_embed_refused():
    state = _tiny_state()
    state["pos_embed"] = np.ones_like(state["pos_embed"])
    with pytest.raises(ValueError, match="pos_embed"):
        convert.load_official_weights(state, config=DiTConfig.tiny())


def test_pt_files(tmp_path):
    import torch  # in the test extra: a missing torch fails here instead of testing less

    path = tmp_path / "model.pt"
    state = _tiny_state()
    torch.save({"state_dict": {k: torch.from_numpy(v) for k, v in state.items()}}, path)
    params, _ = convert.load_official_weights(path, config=DiTConfig.tiny())
    np.testing.assert_array_equal(
        params["input_proj"]["kernel"], state["input_process.poseEmbedding.weight"].T
    )


def test_pt_files_without_torch_name_pytorch(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)  # `import torch` now raises ImportError
    path = tmp_path / "model.pt"
    path.write_bytes(b"not read")
    with pytest.raises(ValueError, match="PyTorch"):
        convert.load_official_weights(path)


def test_unknown_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        convert.load_official_weights(tmp_path / "missing.npz")
    (tmp_path / "w.txt").write_text("x")
    with pytest.raises(ValueError, match="unknown weights format"):
        convert.load_official_weights(tmp_path / "w.txt")
