"""AvatarPoser (REFERENCE §12): the transformer baseline that BoDiffusion is measured against.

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

Loss (`avatarposer_loss`): orient_weight * L1(root 6D) + rot_weight * L1(joints 1..21 6D)
+ pos_weight * L1(joint positions), the positions from FK with the default skeleton and zero
root translation for both the prediction and the target (root-relative: the training batches
carry rotations only, and a root-relative FK loss is what AvatarPoser's FK term measures up to
the translation it copies from the target). Official AvatarPoser weights: 0.02, 1, 1.

Inference over a sequence (`avatarposer_sequence`): "last" runs one causal window per frame
(the past W frames, frame 0 repeated before the start); "sequence" cuts the sequence into
stride-W windows (the last one shifted back to end at the final frame) so every frame is
predicted once. `ik_refine` optionally moves the arm joints so the wrists reach the tracked
controllers (a few Adam steps).

The network is `(params, config)`: params a nested dict of float32 arrays, config a frozen,
hashable dataclass (static under jit), as for the denoisers in `bodiff_jax.models`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from bodiff_jax import kinematics, rotations, skeleton
from bodiff_jax.config import register_model_config
from bodiff_jax.models import boundary
from bodiff_jax.models.layers import Attention, linear

__all__ = [
    "ARM_JOINTS",
    "AvatarPoserConfig",
    "avatarposer_apply",
    "avatarposer_loss",
    "avatarposer_sequence",
    "ik_refine",
    "init_avatarposer",
    "make_avatarposer_loss",
    "num_params",
    "param_shapes",
    "pose_loss_terms",
]

ARM_JOINTS: tuple[int, ...] = (13, 14, 16, 17, 18, 19)  # collars, shoulders, elbows (L, R)
SPARSE_POS = slice(36, 45)  # world positions of head, left wrist, right wrist


@register_model_config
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


def _root_relative_positions(local_6d: jax.Array, offsets: jax.Array) -> jax.Array:
    """(..., 22, 6) -> (..., 22, 3) FK positions with zero root translation."""
    _, pos = kinematics.forward_kinematics(rotations.sixd_to_matrix(local_6d), offsets)
    return pos


def avatarposer_loss(params, config: AvatarPoserConfig, batch: dict,
                     rest_offsets: jax.typing.ArrayLike | None = None):
    """AvatarPoser's L1 loss on one batch -> (scalar loss, dict of scalar metrics).

    batch: x0 (B, W, 22, 6) local 6D targets, sparse (B, W, 54). "last" compares with
    x0[:, -1], "sequence" with every frame. rest_offsets (22, 3) default: the SMPL default
    skeleton. Metrics: orient_l1, rot_l1 (6D units), pos_l1_m (metres, per coordinate),
    mpjpe_rootrel_cm (mean joint distance, root-relative, cm).
    """
    x0 = jnp.asarray(batch["x0"])
    sparse = jnp.asarray(batch["sparse"])
    if x0.ndim != 4 or x0.shape[2:] != (config.num_joints, config.feats):
        raise ValueError(f"batch['x0'] must have shape (B, W, {config.num_joints}, "
                         f"{config.feats}), got {x0.shape}")
    if sparse.shape != x0.shape[:2] + (config.cond_dim,):
        raise ValueError(f"batch['sparse'] must have shape {x0.shape[:2] + (config.cond_dim,)} "
                         f"for x0 {x0.shape}, got {sparse.shape}")
    pred = avatarposer_apply(params, config, sparse)  # (B, 22, 6) | (B, W, 22, 6)
    target = x0[:, -1] if config.predict == "last" else x0
    terms = pose_loss_terms(pred, target, rest_offsets)
    loss = (config.orient_weight * terms["orient_l1"] + config.rot_weight * terms["rot_l1"]
            + config.pos_weight * terms["pos_l1_m"])
    return loss, terms


def pose_loss_terms(pred: jax.Array, target: jax.Array,
                    rest_offsets: jax.typing.ArrayLike | None = None) -> dict[str, jax.Array]:
    """The unweighted terms of AvatarPoser's loss for local 6D poses pred, target (..., 22, 6).

    orient_l1: mean |6D error| of the root (global orientation); rot_l1: the same over joints
    1..21; pos_l1_m: mean |coordinate error| [m] of the FK joint positions (rest_offsets (22, 3),
    default the SMPL default skeleton; zero root translation for both); mpjpe_rootrel_cm: the
    mean joint distance of those positions [cm] (a metric, no gradient).
    """
    offsets = jnp.asarray(skeleton.default_rest_offsets() if rest_offsets is None
                          else rest_offsets, pred.dtype)
    orient = jnp.mean(jnp.abs(pred[..., 0, :] - target[..., 0, :]))
    rot = jnp.mean(jnp.abs(pred[..., 1:, :] - target[..., 1:, :]))
    pos_pred = _root_relative_positions(pred, offsets)  # (..., 22, 3)
    pos_gt = jax.lax.stop_gradient(_root_relative_positions(target, offsets))
    pos = jnp.mean(jnp.abs(pos_pred - pos_gt))
    mpjpe = jnp.mean(jnp.linalg.norm(pos_pred - pos_gt, axis=-1)) * 100.0
    return {"orient_l1": orient, "rot_l1": rot, "pos_l1_m": pos,
            "mpjpe_rootrel_cm": jax.lax.stop_gradient(mpjpe)}


def make_avatarposer_loss(experiment_config):
    """Trainer hook: ExperimentConfig -> loss_fn(params, key, batch) (the key is unused)."""
    config = experiment_config.model
    _check_config(config)

    def loss_fn(params, key, batch):
        del key  # deterministic model, no dropout
        return avatarposer_loss(params, config, batch)

    return loss_fn


# ------------------------------------------------------------------------------------------
# Whole sequences
# ------------------------------------------------------------------------------------------
def _window_rows(num_frames: int, config: AvatarPoserConfig):
    """Static plan over a sequence of `num_frames`: rows (n, W) int64, the sparse frames of
    each window, and for predict="sequence" (win (T,), off (T,)), the window and position in it
    that give each frame (None for "last", whose window t gives frame t)."""
    t, w = num_frames, config.window
    if config.predict == "last":  # window t = frames t-W+1 .. t, frame 0 repeated before 0
        return np.maximum(np.arange(t)[:, None] - (w - 1) + np.arange(w)[None, :], 0), None
    padded = max(t, w)  # a sequence shorter than W is padded at the front with frame 0
    n = -(-padded // w)
    starts = np.minimum(np.arange(n) * w, padded - w)  # stride W, the last one ends at the end
    frames = np.arange(padded - t, padded)  # the real frames, in padded coordinates
    win = np.minimum(frames // w, n - 1)
    rows = np.maximum(starts[:, None] + np.arange(w)[None, :] - (padded - t), 0)  # (n, W)
    return rows, (win, frames - starts[win])


def _bucket(n: int, chunk: int) -> int:
    """Batch size for n items: the power of two >= n, at most `chunk` (few distinct shapes)."""
    return min(chunk, 1 << max(n - 1, 0).bit_length())


def _traced(*trees) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(trees))


@functools.partial(jax.jit, static_argnames=("config",))
def _apply_windows(params, config: AvatarPoserConfig, windows: jax.Array) -> jax.Array:
    return avatarposer_apply(params, config, windows)


def avatarposer_sequence(params, config: AvatarPoserConfig, sparse: jax.typing.ArrayLike, *,
                         chunk: int = 256) -> jax.Array:
    """Poses of a whole sequence: sparse (T, 54) -> local 6D (T, 22, 6) float32.

    "last": frame t is predicted from frames t-W+1 .. t (causal; frames before 0 repeat
    frame 0). "sequence": stride-W windows, the final one shifted back to end at frame T-1 (a
    sequence shorter than W is padded at the front with frame 0), each frame taken from the
    first window that covers it.

    The windows are gathered on the host and run in batches of up to `chunk` windows (powers
    of two), so sequences of any length share a handful of compiled shapes. Under jit (traced
    inputs) the same computation runs as one traced `lax.map` instead.
    """
    _check_config(config)
    if np.ndim(sparse) != 2 or np.shape(sparse)[-1] != config.cond_dim or len(sparse) < 1:
        raise ValueError(f"sparse must have shape (T, {config.cond_dim}), got "
                         f"{np.shape(sparse)}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    rows, plan = _window_rows(int(np.shape(sparse)[0]), config)
    n, w = rows.shape
    if _traced(params, sparse):
        windows = jnp.take(jnp.asarray(sparse), jnp.asarray(rows), axis=0)  # (n, W, 54)
        out = jax.lax.map(lambda s: avatarposer_apply(params, config, s[None])[0], windows,
                          batch_size=min(chunk, n))
        return out if plan is None else out[jnp.asarray(plan[0]), jnp.asarray(plan[1])]
    host = np.asarray(sparse, np.float32)
    size = _bucket(n, chunk)
    count = -(-n // size)
    rows = np.concatenate([rows, np.zeros((count * size - n, w), rows.dtype)])  # whole batches
    out = np.concatenate([
        np.asarray(_apply_windows(params, config, host[rows[i * size:(i + 1) * size]]))
        for i in range(count)])[:n]  # (n, 22, 6) | (n, W, 22, 6)
    return jnp.asarray(out if plan is None else out[plan[0], plan[1]])  # (T, 22, 6)


# ------------------------------------------------------------------------------------------
# Hand IK refinement
# ------------------------------------------------------------------------------------------
@functools.partial(jax.jit, static_argnames=("method",))
def _ik_jit(local_6d, sparse, rest_offsets, lr, steps, method: str):
    rot = rotations.sixd_to_matrix(local_6d, method=method)  # (T, 22, 3, 3)
    tracked = sparse[:, SPARSE_POS].reshape(sparse.shape[0], 3, 3)  # (T, 3, 3) head, lw, rw
    arm = np.asarray(ARM_JOINTS)

    def posed(delta):  # delta (T, 6, 3) axis-angle applied after each arm joint's rotation
        return rot.at[:, arm].set(rot[:, arm] @ rotations.axis_angle_to_matrix(delta))

    def loss(delta):
        _, pos = kinematics.forward_kinematics(posed(delta), rest_offsets)  # (T, 22, 3)
        pos = pos - pos[:, skeleton.HEAD, None] + tracked[:, 0, None]  # head on the tracked head
        err = pos[:, list(skeleton.HAND_JOINTS)] - tracked[:, 1:]  # (T, 2, 3)
        return jnp.sum(err * err)  # frames are independent: a sum keeps per-frame gradients

    opt = optax.adam(lr)
    delta = jnp.zeros((rot.shape[0], arm.size, 3), rot.dtype)

    def step(_, carry):
        delta, state = carry
        grads = jax.grad(loss)(delta)
        updates, state = opt.update(grads, state, delta)
        return optax.apply_updates(delta, updates), state

    # a traced step count: one compile serves every `steps`
    delta, _ = jax.lax.fori_loop(0, steps, step, (delta, opt.init(delta)))
    return rotations.matrix_to_sixd(posed(delta))


def ik_refine(local_6d: jax.typing.ArrayLike, sparse: jax.typing.ArrayLike,
              rest_offsets: jax.typing.ArrayLike | None = None, *, steps: int = 5,
              lr: float = 0.02, method: str = "gram_schmidt", chunk: int = 1024) -> jax.Array:
    """Moves the arm joints (collars, shoulders, elbows: 13, 14, 16, 17, 18, 19) so the
    wrists approach the tracked controllers; returns refined local 6D (T, 22, 6).

    local_6d (T, 22, 6) predicted local rotations; sparse (T, 54) whose columns 36:45 are the
    tracked head, left-wrist and right-wrist world positions; rest_offsets (22, 3) (default:
    the SMPL default skeleton). The body is placed with its head on the tracked head, then
    `steps` Adam steps (learning rate `lr`, radians) on an axis-angle correction applied after
    each arm joint's local rotation minimise the squared wrist error. Every joint is returned
    as an orthonormal 6D (decoded with `method`); joints off the arm chain keep their rotation.
    Frames run in chunks of up to `chunk` (one compile for any T); jit-able as well.
    """
    local_6d = jnp.asarray(local_6d)
    sparse = jnp.asarray(sparse, local_6d.dtype)
    if local_6d.ndim != 3 or local_6d.shape[1:] != (skeleton.NUM_JOINTS, 6):
        raise ValueError(f"local_6d must have shape (T, 22, 6), got {local_6d.shape}")
    if sparse.shape != (local_6d.shape[0], 54):
        raise ValueError(f"sparse must have shape ({local_6d.shape[0]}, 54) for local_6d "
                         f"{local_6d.shape}, got {sparse.shape}")
    if isinstance(steps, int) and steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    offsets = jnp.asarray(skeleton.default_rest_offsets() if rest_offsets is None
                          else rest_offsets, local_6d.dtype)
    if offsets.shape != (skeleton.NUM_JOINTS, 3):
        raise ValueError(f"rest_offsets must have shape (22, 3), got {offsets.shape}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    lr = jnp.asarray(lr, local_6d.dtype)
    steps = jnp.asarray(steps, jnp.int32)
    if _traced(local_6d, sparse, offsets, lr, steps):
        return _ik_jit(local_6d, sparse, offsets, lr, steps, method)
    # Frames are independent (Adam is elementwise, the loss a sum over frames): run fixed-size
    # chunks, the last one padded by repeating its final frame, so any T reuses one compile.
    t = local_6d.shape[0]
    size = _bucket(t, chunk)
    count = -(-t // size)
    idx = np.minimum(np.arange(count * size), t - 1)
    pose_h, sparse_h = np.asarray(local_6d)[idx], np.asarray(sparse)[idx]
    out = np.concatenate([
        np.asarray(_ik_jit(pose_h[i * size:(i + 1) * size], sparse_h[i * size:(i + 1) * size],
                           offsets, lr, steps, method)) for i in range(count)])
    return jnp.asarray(out[:t])


# ------------------------------------------------------------------------------------------
# Registration: bodiff_jax.models.init_params / count_params and the trainer know this model.
# ------------------------------------------------------------------------------------------
def _not_a_denoiser(params, config, x_t, t, sparse):
    raise ValueError("AvatarPoser is a regressor, not a denoiser: use "
                     "bodiff_jax.models.avatarposer.avatarposer_apply(params, config, sparse)")


def _register() -> None:
    from bodiff_jax import train
    from bodiff_jax.models import register_backbone

    register_backbone(AvatarPoserConfig, init=init_avatarposer, apply=_not_a_denoiser)
    train.register_model(AvatarPoserConfig, loss_factory=make_avatarposer_loss,
                         init_fn=init_avatarposer)


_register()
