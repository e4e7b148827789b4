"""Official BoDiffusion (PyTorch) weights <-> our params.

    params, config = load_official_weights("model.npz")          # no torch needed
    params, config = load_official_weights("ema_0.9999_600000.pt")  # needs torch
    state_dict = export_official_state_dict(params, config)       # name -> np.ndarray

    params, experiment = load_official_experiment("model.pt")   # + the config to sample with

Names and shapes of the official state dict: `official_shapes(config)` (docs/REFERENCE.md section 6).
PyTorch `nn.Linear.weight` is (out, in); our kernels are (in, out), so every Linear weight is
transposed. The per-block `blocks.{i}.adaLN_modulation.1.{weight,bias}` (6D, D) / (6D,) are
stacked into our `adaln.kernel` (D, depth, 6, D) / `adaln.bias` (depth, 6, D) (see
`bodiff_jax.models.dit`). `pos_embed` (1, W, D) is a frozen buffer in the official model: all
zeros there (config pos_embed="zero"); a sin-cos table maps to pos_embed="sincos"; anything else
cannot be represented and is refused. The final-adaLN variant (not in the official release) uses
the DiT name `final_layer.adaLN_modulation.1.{weight,bias}`.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from bodiff_jax.config import DataConfig, ExperimentConfig
from bodiff_jax.diffusion.schedule import DiffusionConfig
from bodiff_jax.errors import UserError
from bodiff_jax.models.dit import DiTConfig, param_shapes
from bodiff_jax.models.layers import sincos_pos_embed

_HEAD_DIM = 64  # official: 384 / 6 heads; used to infer heads when the width differs
_WRAPPER_KEYS = ("state_dict", "model", "model_state_dict", "module", "ema")


class WeightsError(UserError):
    """A state dict that does not fit the network (names the tensor and both shapes)."""


# ------------------------------------------------------------------------------------------
# The name map: official tensor name -> (our param path, kind)
# ------------------------------------------------------------------------------------------
def _linear(official: str, ours: tuple[str, ...], bias: bool = True):
    yield f"{official}.weight", ours + ("kernel",), "linear"
    if bias:
        yield f"{official}.bias", ours + ("bias",), "copy"


def _name_map(config: DiTConfig):
    """Yield (official name, our path tuple, kind) for every official tensor of `config`."""
    yield from _linear("cond_emb.projections", ("cond_proj",), bias=False)
    yield from _linear("input_process.poseEmbedding", ("input_proj",))
    yield from _linear("embed_timestep.mlp.0", ("time_embed", "fc1"))
    yield from _linear("embed_timestep.mlp.2", ("time_embed", "fc2"))
    for i in range(config.depth):
        blk = ("blocks", str(i))
        yield from _linear(f"blocks.{i}.attn.qkv", blk + ("attn", "qkv"))
        yield from _linear(f"blocks.{i}.attn.proj", blk + ("attn", "proj"))
        yield from _linear(f"blocks.{i}.mlp.fc1", blk + ("mlp", "fc1"))
        yield from _linear(f"blocks.{i}.mlp.fc2", blk + ("mlp", "fc2"))
        yield f"blocks.{i}.adaLN_modulation.1.weight", ("adaln", "kernel", i), "adaln_w"
        yield f"blocks.{i}.adaLN_modulation.1.bias", ("adaln", "bias", i), "adaln_b"
    if config.final_layer == "adaln":
        yield "final_layer.adaLN_modulation.1.weight", ("final_adaln", "kernel", 0), "adaln_w"
        yield "final_layer.adaLN_modulation.1.bias", ("final_adaln", "bias", 0), "adaln_b"
    yield from _linear("out.poseFinal", ("output_proj",))
    yield from _linear("out.featsFinal", ("feats_out",))


def official_shapes(config: DiTConfig) -> dict[str, tuple[int, ...]]:
    """Official tensor name -> PyTorch shape for `config` (including the pos_embed buffer)."""
    ours = param_shapes(config)
    shapes = {"pos_embed": (1, config.window, config.width)}
    for name, path, kind in _name_map(config):
        node = ours
        for key in path[:2] if kind.startswith("adaln") else path:
            node = node[key]
        if kind == "linear":
            shapes[name] = tuple(reversed(node))
        elif kind == "copy":
            shapes[name] = tuple(node)
        elif kind == "adaln_w":  # ours (D, L, K, D) -> one (K * D, D)
            shapes[name] = (node[2] * node[3], node[0])
        else:  # adaln_b: ours (L, K, D) -> (K * D,)
            shapes[name] = (node[1] * node[2],)
    return shapes


# ------------------------------------------------------------------------------------------
# Loading
# ------------------------------------------------------------------------------------------
def read_state_dict(path_or_mapping) -> dict[str, np.ndarray]:
    """A flat name -> float array dict from a mapping, an `.npz`, or a `.pt` / `.pth` file.

    Unwraps a checkpoint dict holding the state dict under 'state_dict' / 'model' / ... and
    strips DataParallel's 'module.' prefixes. Values may be numpy arrays or torch tensors.
    """
    if isinstance(path_or_mapping, (str, os.PathLike)):
        path = Path(path_or_mapping)
        if not path.is_file():
            raise FileNotFoundError(f"no weights file at {path}")
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as npz:
                mapping = {k: npz[k] for k in npz.files}
        elif path.suffix in (".pt", ".pth", ".bin", ".ckpt"):
            mapping = _torch_load(path)
        else:
            raise WeightsError(f"{path}: unknown weights format (expected .npz, .pt or .pth)")
        source = str(path)
    elif isinstance(path_or_mapping, Mapping):
        mapping, source = path_or_mapping, "the mapping"
    else:
        raise TypeError(f"expected a path or a mapping, got {type(path_or_mapping).__name__}")

    mapping = _unwrap(mapping, source)
    out = {}
    for name, value in mapping.items():
        key = name.removeprefix("module.")
        out[key] = _to_numpy(value, key, source)
    return out


def _torch_load(path: Path) -> Mapping:
    try:
        import torch
    except ImportError:
        raise WeightsError(
            f"{path}: reading .pt files needs PyTorch (pip install 'bodiff-jax[torch]'); "
            "or convert once to .npz: np.savez(out, **{k: v.numpy() for k, v in sd.items()})"
        ) from None
    obj = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(obj, Mapping):
        raise WeightsError(f"{path}: expected a state dict, got {type(obj).__name__}")
    return obj


def _unwrap(mapping: Mapping, source: str) -> Mapping:
    for _ in range(3):  # e.g. {"model": {"state_dict": {...}}}
        if any(_is_array(v) for v in mapping.values()):
            return mapping
        inner = next(
            (mapping[k] for k in _WRAPPER_KEYS if isinstance(mapping.get(k), Mapping)), None
        )
        if inner is None:
            break
        mapping = inner
    if not any(_is_array(v) for v in mapping.values()):
        raise WeightsError(f"{source}: no tensors found (keys: {sorted(mapping)[:8]})")
    return mapping


def _is_array(value) -> bool:
    return hasattr(value, "shape") and hasattr(value, "dtype")


def _to_numpy(value, name: str, source: str) -> np.ndarray:
    if hasattr(value, "detach"):  # torch.Tensor, without importing torch
        value = value.detach().cpu().float().numpy()
    if not _is_array(value):
        raise WeightsError(f"{source}: tensor {name!r} is a {type(value).__name__}, not an array")
    arr = np.asarray(value)
    if not np.issubdtype(arr.dtype, np.floating):
        raise WeightsError(f"{source}: tensor {name!r} has dtype {arr.dtype}, expected floating")
    return arr


def infer_config(state: Mapping[str, np.ndarray], *, heads: int | None = None) -> DiTConfig:
    """Read the architecture off tensor shapes (width, depth, MLP ratio, window, output size).

    Heads cannot be seen in the shapes: `heads` or width / 64 (the official head size).
    feats and cond_dim keep the defaults (6, 54); `load_official_weights` then checks every
    shape against the inferred config, so an inconsistent state dict still fails clearly.
    """

    def need(name):
        if name not in state:
            raise WeightsError(f"missing tensor {name!r}: cannot infer the architecture")
        return np.shape(state[name])

    width, _ = need("input_process.poseEmbedding.weight")
    depth = len({int(m.group(1)) for k in state if (m := re.match(r"blocks\.(\d+)\.", k))})
    if depth == 0:
        raise WeightsError("no tensors named blocks.<i>.*: not a BoDiffusion DiT state dict")
    hidden = need("blocks.0.mlp.fc1.weight")[0]
    time_freq = need("embed_timestep.mlp.0.weight")[1]
    joints = need("cond_emb.projections.weight")[0]
    out_channels = need("out.featsFinal.weight")[0]
    pos = state.get("pos_embed")
    window = int(np.shape(pos)[1]) if pos is not None and np.ndim(pos) == 3 else 41
    base = DiTConfig()
    try:
        return DiTConfig(
            window=window,
            num_joints=int(joints),
            width=int(width),
            depth=depth,
            heads=heads if heads is not None else max(1, int(width) // _HEAD_DIM),
            mlp_ratio=float(hidden) / float(width),
            time_freq_dim=int(time_freq),
            pos_embed=_pos_embed_kind(pos, window, int(width)) if pos is not None else "zero",
            final_layer="adaln" if "final_layer.adaLN_modulation.1.weight" in state else "linear",
            learn_sigma=int(out_channels) == 2 * base.feats,
        )
    except ValueError as err:
        raise WeightsError(f"state dict shapes give an invalid config: {err}") from None


def _pos_embed_kind(pos: np.ndarray, window: int, width: int) -> str:
    pos = np.asarray(pos, np.float64)
    if not np.any(pos):
        return "zero"
    if pos.shape == (1, window, width) and np.allclose(
        pos[0],
        sincos_pos_embed(window, width),
        atol=1e-5,  # float32 table rounding
    ):
        return "sincos"
    raise WeightsError(
        "tensor 'pos_embed' is neither all zeros (official) nor the sin-cos table; "
        f"a learned positional embedding of shape {pos.shape} is not supported"
    )


def load_official_weights(
    path_or_mapping, *, config: DiTConfig | None = None, strict: bool = True
) -> tuple[dict[str, Any], DiTConfig]:
    """Official state dict -> (params, config).

    `path_or_mapping`: a name -> array mapping (numpy or torch), an `.npz` of the state dict,
    or a `.pt` / `.pth` checkpoint (needs torch). Without `config` the architecture is read
    off the shapes (the released model gives `DiTConfig.official()`). A missing or wrongly
    shaped tensor raises `WeightsError` (a ValueError) naming it and both shapes; unexpected
    extra tensors raise too when `strict`, else they are ignored.
    """
    state = read_state_dict(path_or_mapping)
    if config is None:
        config = infer_config(state)
    expected = official_shapes(config)

    missing = [n for n in expected if n not in state]
    if missing:
        details = ", ".join(f"{n!r} (expected shape {expected[n]})" for n in missing[:6])
        more = f" and {len(missing) - 6} more" if len(missing) > 6 else ""
        raise WeightsError(f"missing tensor(s) for {_short(config)}: {details}{more}")
    for name, shape in expected.items():
        if tuple(state[name].shape) != shape:
            raise WeightsError(
                f"tensor {name!r}: expected shape {shape}, got {tuple(state[name].shape)}"
            )
    extra = sorted(set(state) - set(expected))
    if extra and strict:
        raise WeightsError(f"unexpected tensor(s) not used by {_short(config)}: {extra[:10]}")

    kind = _pos_embed_kind(state["pos_embed"], config.window, config.width)
    if kind != config.pos_embed:
        raise WeightsError(
            f"tensor 'pos_embed' is a {kind} table but config has {config.pos_embed!r}"
        )

    params = jax.tree.map(
        lambda shape: np.zeros(shape, np.float32), param_shapes(config),
        is_leaf=lambda x: isinstance(x, tuple),
    )  # fmt: skip
    for name, path, kind in _name_map(config):
        value = np.asarray(state[name], np.float32)
        if kind == "linear":
            _set(params, path, value.T)
        elif kind == "copy":
            _set(params, path, value)
        else:  # adaLN: (K * D, D) weight / (K * D,) bias of block i into the stacked arrays
            stacked = _get(params, path[:2])
            d = stacked.shape[-1]
            if kind == "adaln_w":
                stacked[:, path[2]] = value.T.reshape(d, -1, d)  # (D, K, D)
            else:
                stacked[path[2]] = value.reshape(-1, d)  # (K, D)
    return jax.tree.map(jnp.asarray, params), config


def official_experiment(model_config: DiTConfig):
    """The ExperimentConfig official weights are sampled with: the DiT read off the tensors,
    the official diffusion (1000 linear steps, eps prediction, learned variance), windows of
    the model's length (41)."""
    return ExperimentConfig(name="official-weights", model=model_config,
                            diffusion=DiffusionConfig(predict="eps"),
                            data=DataConfig(window=model_config.window))


def load_official_experiment(path_or_mapping):
    """(params, ExperimentConfig) of official weights, ready for `evaluate.predict_sequence` /
    `inference.sample_sequence` with the official test script's settings (sampler "official",
    50 steps, stride 20). A file that cannot be read or does not fit raises WeightsError (a
    UserError) naming it."""
    source = path_or_mapping if isinstance(path_or_mapping, (str, os.PathLike)) else None
    try:
        params, model_config = load_official_weights(path_or_mapping)
    except FileNotFoundError as err:
        raise WeightsError(str(err)) from err
    except WeightsError:
        raise
    except (OSError, EOFError, ValueError) as err:  # a damaged zip / pickle
        raise WeightsError(f"{source or 'weights'}: cannot be read as a state dict ({err})"
                           ) from err
    return params, official_experiment(model_config)


def _short(config: DiTConfig) -> str:
    return f"DiT(width={config.width}, depth={config.depth}, final_layer={config.final_layer!r})"


def _get(tree, path):
    for key in path:
        tree = tree[key]
    return tree


def _set(tree, path, value):
    _get(tree, path[:-1])[path[-1]] = value


# ------------------------------------------------------------------------------------------
# Export (the inverse)
# ------------------------------------------------------------------------------------------
def export_official_state_dict(params, config: DiTConfig | None = None) -> dict[str, np.ndarray]:
    """params -> official name -> float32 np.ndarray (PyTorch layouts, with `pos_embed`).

    Without `config`, depth and width are read off `params` and the rest is official.
    `load_official_weights(export_official_state_dict(p, c), config=c)` returns p exactly.
    """
    if config is None:
        config = _config_from_params(params)
    pos = np.zeros((1, config.window, config.width), np.float32)
    if config.pos_embed == "sincos":
        pos[0] = sincos_pos_embed(config.window, config.width)
    state = {"pos_embed": pos}
    for name, path, kind in _name_map(config):
        if kind == "linear":
            value = np.asarray(_get(params, path)).T
        elif kind == "copy":
            value = np.asarray(_get(params, path))
        else:
            stacked = np.asarray(_get(params, path[:2]))
            d = stacked.shape[-1]
            if kind == "adaln_w":
                value = stacked[:, path[2]].reshape(d, -1).T  # (K * D, D)
            else:
                value = stacked[path[2]].reshape(-1)  # (K * D,)
        state[name] = np.ascontiguousarray(value, dtype=np.float32)
    return state


def _config_from_params(params) -> DiTConfig:
    """The official config with width, depth, MLP size, time features and heads from shapes."""
    try:
        d = np.shape(params["input_proj"]["kernel"])[1]
        hidden = np.shape(params["blocks"]["0"]["mlp"]["fc1"]["kernel"])[1]
        time_freq = np.shape(params["time_embed"]["fc1"]["kernel"])[0]
        out_channels = np.shape(params["feats_out"]["kernel"])[1]
        depth = len(params["blocks"])
    except (KeyError, TypeError, ValueError) as err:
        raise WeightsError(f"params are not DiT params (missing {err}); pass config=") from None
    base = DiTConfig.official()
    return dataclasses.replace(
        base, width=int(d), depth=depth, heads=max(1, int(d) // _HEAD_DIM),
        mlp_ratio=float(hidden) / float(d), time_freq_dim=int(time_freq),
        final_layer="adaln" if "final_adaln" in params else "linear",
        learn_sigma=int(out_channels) == 2 * base.feats,
    )  # fmt: skip
