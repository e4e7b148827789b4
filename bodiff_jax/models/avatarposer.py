"""AvatarPoser (docs/REFERENCE.md section 12): the transformer baseline that BoDiffusion is measured against.

A deterministic regressor from a window of sparse tracking frames to one body pose (or to the
pose of every frame of the window). No diffusion, no timestep: trained with an L1 loss on the
6D rotations and on the joint positions given by forward kinematics.

    sparse (B, W, 54)
    embed Linear(54 -> D)                                   -> (B, W, D)   (no positional code)
    layers x post-norm encoder layer:                           (B, W, D)
        x = LN(x + MHA(x));  x = LN(x + Linear(ReLU(Linear(x))))     (FFN D -> ffn -> D)
    predict="last":     the last token h[:, -1]             -> (B, D)
    predict="sequence": every token                         -> (B, W, D)
    stabilizer: Linear(D -> 256) ReLU Linear(256 -> 6)       global orientation 6D (joint 0)
    decoder:    Linear(D -> 256) ReLU Linear(256 -> 21 * 6)  local 6D of joints 1..21
    output: (B, 22, 6) or (B, W, 22, 6) local 6D, root first (= global orientation)

Variants (`AvatarPoserConfig.<preset>()`):
    single_frame()  the paper's model: D 256, 3 layers, 8 heads, FFN 2048: 4,124,804 params
    sequence()      the same network predicting the whole window (seed Table 1, row 3)
    large()         AvatarPoser-Large: D 512, 7 layers, 8 heads, FFN 2048: 22,391,428 params
    tiny()          D 32, 1 layer, for tests and the CPU demo

Loss (`bodiff_jax.training.losses.avatarposer_loss`): orient_weight * L1(root 6D) + rot_weight * L1(joints 1..21 6D)
+ pos_weight * L1(joint positions), the positions from FK with the default skeleton and zero
root translation for both the prediction and the target (root-relative: the training batches
carry rotations only, and a root-relative FK loss is what AvatarPoser's FK term measures up to
the translation it copies from the target). Official AvatarPoser weights: 0.02, 1, 1.

Inference over a sequence (`bodiff_jax.inference.sequence.regress_sequence`): "last" runs one causal window per frame
(the past W frames, frame 0 repeated before the start); "sequence" cuts the sequence into
stride-W windows (the last one shifted back to end at the final frame) so every frame is
predicted once. `inference.ik_refine` optionally moves the arm joints so the wrists reach the tracked
controllers (a few Adam steps).

The network is `(params, config)`: params a nested dict of float32 arrays, config a frozen,
hashable dataclass (static under jit), as for the denoisers in `bodiff_jax.models`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import jax
import jax.numpy as jnp
from flax import nnx

from bodiff_jax.models import boundary
from bodiff_jax.models.layers import Attention, linear

__all__ = [
    "AvatarPoserConfig",
    "avatarposer_apply",
    "init_avatarposer",
    "num_params",
    "param_shapes",
]


@dataclasses.dataclass(frozen=True, kw_only=True)
class AvatarPoserConfig:
    """Hyper-parameters of AvatarPoser (hashable: a static jit argument).

    window: W, sparse frames the model sees (the trainer's data.window must match).
    predict: "last" = the pose of the window's last frame (the paper's model); "sequence" =
      the pose of every frame of the window.
    dropout: kept for parity with the official config; must be 0 (dropout is not applied).
    rot_weight / orient_weight / pos_weight: loss weights of L1(joints 1..21 6D), L1(root
      6D) and L1(FK positions, metres). Official: 1, 0.02 (the paper says 0.05), 1.
    """

    backbone: Literal["avatarposer"] = "avatarposer"
    window: int = 41
    num_joints: int = 22
    feats: int = 6
    cond_dim: int = 54
    embed: int = 256
    layers: int = 3
    heads: int = 8
    ffn: int = 2048
    head_hidden: int = 256
    dropout: float = 0.0
    norm_eps: float = 1e-5
    predict: Literal["last", "sequence"] = "last"
    rot_weight: float = 1.0
    orient_weight: float = 0.02
    pos_weight: float = 1.0

    def __post_init__(self):
        if self.backbone != "avatarposer":
            raise ValueError(
                f"AvatarPoserConfig.backbone must be 'avatarposer', got {self.backbone!r}")
        for name in ("window", "num_joints", "feats", "cond_dim", "embed", "layers", "heads",
                     "ffn", "head_hidden"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"AvatarPoserConfig.{name} must be a positive int, got {value!r}")
        if self.embed % self.heads:
            raise ValueError(
                f"AvatarPoserConfig.embed {self.embed} not divisible by heads {self.heads}")
        if self.predict not in ("last", "sequence"):
            raise ValueError(
                f"AvatarPoserConfig.predict must be 'last' or 'sequence', got {self.predict!r}")
        if self.dropout != 0.0:
            raise ValueError(
                f"AvatarPoserConfig.dropout must be 0.0 (dropout is not applied), "
                f"got {self.dropout!r}")
        for name in ("rot_weight", "orient_weight", "pos_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"AvatarPoserConfig.{name} must be >= 0, got "
                                 f"{getattr(self, name)!r}")
        if self.norm_eps <= 0:
            raise ValueError(f"AvatarPoserConfig.norm_eps must be > 0, got {self.norm_eps!r}")

    # Presets -------------------------------------------------------------------------------
    @classmethod
    def single_frame(cls, **kw) -> AvatarPoserConfig:
        """The paper's AvatarPoser: last-frame pose, D 256, 3 layers, FFN 2048 (4.12 M)."""
        return cls(**kw)

    @classmethod
    def sequence(cls, **kw) -> AvatarPoserConfig:
        """The same network predicting the pose of every frame of the window."""
        return cls(**{"predict": "sequence", **kw})

    @classmethod
    def large(cls, **kw) -> AvatarPoserConfig:
        """AvatarPoser-Large: D 512, 7 layers, 8 heads, FFN 2048 (22.39 M parameters)."""
        return cls(**{"embed": 512, "layers": 7, "heads": 8, "ffn": 2048, **kw})

    @classmethod
    def tiny(cls, **kw) -> AvatarPoserConfig:
        """A small model for tests and the CPU demo (D 32, 1 layer, 4 heads, FFN 64)."""
        return cls(**{"embed": 32, "layers": 1, "heads": 4, "ffn": 64, "head_hidden": 32, **kw})

    @property
    def out_joints(self) -> int:
        """Joints the decoder predicts (all but the root): 21."""
        return self.num_joints - 1


# ------------------------------------------------------------------------------------------
# Modules
# ------------------------------------------------------------------------------------------
class EncoderLayer(nnx.Module):
    """PyTorch `nn.TransformerEncoderLayer` (post-norm, ReLU), without dropout."""

    def __init__(self, config: AvatarPoserConfig, *, rngs: nnx.Rngs):
        d = config.embed
        self.attn = Attention(d, config.heads, rngs=rngs, init="xavier")  # as nn.MultiheadAttention
        self.norm1 = nnx.LayerNorm(d, epsilon=config.norm_eps, rngs=rngs)
        self.fc1 = linear(d, config.ffn, rngs=rngs)
        self.fc2 = linear(config.ffn, d, rngs=rngs)
        self.norm2 = nnx.LayerNorm(d, epsilon=config.norm_eps, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """(B, W, D) -> (B, W, D)."""
        x = self.norm1(x + self.attn(x))
        return self.norm2(x + self.fc2(jax.nn.relu(self.fc1(x))))


class Head(nnx.Module):
    """Linear(D -> hidden) -> ReLU -> Linear(hidden -> out)."""

    def __init__(self, d: int, hidden: int, out: int, *, rngs: nnx.Rngs):
        self.fc1 = linear(d, hidden, rngs=rngs)
        self.fc2 = linear(hidden, out, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.fc2(jax.nn.relu(self.fc1(x)))


class AvatarPoser(nnx.Module):
    """See the module docstring for the data flow."""

    def __init__(self, config: AvatarPoserConfig, *, rngs: nnx.Rngs):
        self.config = config
        self.embed = linear(config.cond_dim, config.embed, rngs=rngs)
        self.blocks = nnx.Dict(
            {str(i): EncoderLayer(config, rngs=rngs) for i in range(config.layers)})
        self.stabilizer = Head(config.embed, config.head_hidden, config.feats, rngs=rngs)
        self.decoder = Head(config.embed, config.head_hidden, config.out_joints * config.feats,
                            rngs=rngs)

    def __call__(self, sparse: jax.Array) -> jax.Array:
        """sparse (B, W, 54) -> (B, 22, 6) ("last") or (B, W, 22, 6) ("sequence")."""
        cfg = self.config
        h = self.embed(sparse)  # (B, W, D)
        for i in range(cfg.layers):
            h = self.blocks[str(i)](h)  # (B, W, D)
        if cfg.predict == "last":
            h = h[:, -1]  # (B, D)
        orient = self.stabilizer(h)[..., None, :]  # (..., 1, 6)
        joints = self.decoder(h).reshape(h.shape[:-1] + (cfg.out_joints, cfg.feats))  # (..., 21, 6)
        return jnp.concatenate([orient, joints], axis=-2)  # (..., 22, 6)


# ------------------------------------------------------------------------------------------
# The functional boundary
# ------------------------------------------------------------------------------------------
def init_avatarposer(key: jax.Array, model_config: AvatarPoserConfig) -> dict[str, Any]:
    """Fresh parameters (a plain nested dict of float32 arrays) for `model_config`."""
    _check_config(model_config)
    return boundary.init(AvatarPoser, model_config, key)


def param_shapes(config: AvatarPoserConfig) -> dict[str, Any]:
    """Nested dict of parameter shapes as tuples (no allocation)."""
    return boundary.param_shapes(AvatarPoser, config)


def num_params(config: AvatarPoserConfig) -> int:
    """Number of parameters of `config` (single_frame: 4,124,804; large: 22,391,428)."""
    return boundary.num_params(AvatarPoser, config)


def _check_config(config) -> None:
    if not isinstance(config, AvatarPoserConfig):
        raise TypeError(f"expected an AvatarPoserConfig, got {type(config).__name__}")


def avatarposer_apply(params, config: AvatarPoserConfig,
                      sparse: jax.typing.ArrayLike) -> jax.Array:
    """Pure forward: sparse (B, W, 54) -> local 6D (B, 22, 6) ("last") or (B, W, 22, 6)
    ("sequence"), root first. Any W works (no positional encoding); jit with config static."""
    _check_config(config)
    sparse = jnp.asarray(sparse)
    if sparse.ndim != 3 or sparse.shape[-1] != config.cond_dim or sparse.shape[1] < 1:
        raise ValueError(
            f"sparse must have shape (B, W, {config.cond_dim}), got {sparse.shape}")
    model = boundary.merge(AvatarPoser, config, params)
    return model(sparse)
