"""FID with a motion feature extractor trained by the project ("FID (bodiff extractor)").

The paper's FID uses a pretrained motion feature extractor that cannot be had here, so this
module trains its own: a small temporal convolutional autoencoder over windows of motion
(joint positions (N, W, 22, 3) or 6D rotations (N, W, 22, 6)). The encoder's pooled latent is
the feature; the Frechet distance between the feature Gaussians of real and generated windows
is the FID. Numbers are comparable between methods measured with the same saved extractor,
and never with the paper's (report them under the name FID_NAME).

Pure-function style: ``init_extractor(key, config) -> params`` (a nested dict of arrays),
``train_extractor(key, windows, steps) -> (params, losses)``, ``extract(params, windows) ->
(N, D)``. Everything ``extract`` needs (window, feature kind, normalisation statistics) is in
the params' shapes and arrays, so a loaded extractor needs no config to run.

Preprocessing (inside the encoder): positions are made relative to the pelvis of the window's
first frame (the world placement of a window says nothing about its quality), each frame is
flattened and concatenated with its frame-to-frame difference (so velocity and jitter are
first-class inputs), and features are standardised with the training set's statistics.

Architecture: Linear(2JF -> H), ``num_layers`` residual blocks of GELU(Conv1d over time, kernel
k), pooling by mean and standard deviation over time (2H), Linear(2H -> D) = the feature. The
decoder, used only for training, maps D -> H -> W * 2JF and is trained with MSE on the
standardised input.

Typical use (the evaluation pipeline)::

    train_w = windows_from_sequences(train_positions, window=41, stride=10)  # (N, 41, 22, 3)
    params, losses = train_extractor(jax.random.key(0), train_w, steps=1000)
    save_extractor(run_dir / "fid_extractor.npz", params)   # + fid_extractor.json
    fid = compute_fid(params, real_test_windows, generated_windows)  # report as FID_NAME
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import zipfile
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from bodiff_jax.io import fileio

FID_NAME = "FID (bodiff extractor)"
_FORMAT_VERSION = 1

Params = dict[str, dict[str, Any]]


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExtractorConfig:
    """Hyper-parameters of the feature extractor.

    window: frames per window W (the extractor is tied to it).
    num_joints: J. feats: 3 for positions in metres, 6 for 6D rotations.
    hidden: width H of the temporal convolutions. latent: feature size D.
    kernel: temporal kernel size (odd). num_layers: residual conv blocks.
    """

    window: int = 41
    num_joints: int = 22
    feats: int = 3
    hidden: int = 64
    latent: int = 32
    kernel: int = 5
    num_layers: int = 2

    def __post_init__(self):
        if self.feats not in (3, 6):
            raise ValueError(
                f"ExtractorConfig.feats must be 3 (positions) or 6 (6D), got {self.feats}"
            )
        if self.kernel < 1 or self.kernel % 2 == 0:
            raise ValueError(f"ExtractorConfig.kernel must be odd and positive, got {self.kernel}")
        for name in ("window", "num_joints", "hidden", "latent", "num_layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"ExtractorConfig.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def in_dim(self) -> int:
        return 2 * self.num_joints * self.feats


# ----------------------------------------------------------------------------- parameters


def _weight_shapes(c: ExtractorConfig) -> dict[str, tuple[int, ...]]:
    """name -> shape of every weight matrix (biases are zero-initialised)."""
    shapes = {"enc/in": (c.in_dim, c.hidden)}
    for i in range(c.num_layers):
        shapes[f"enc/conv{i}"] = (c.kernel, c.hidden, c.hidden)  # (k, in, out) = "WIO"
    shapes["enc/out"] = (2 * c.hidden, c.latent)
    shapes["dec/hidden"] = (c.latent, c.hidden)
    shapes["dec/out"] = (c.hidden, c.window * c.in_dim)
    return shapes


def init_extractor(key: jax.Array, config: ExtractorConfig) -> Params:
    """Random parameters: weights N(0, 1 / fan_in), zero biases, identity normalisation
    (training replaces it with the training set's statistics).

    All weights come from ONE normal draw, sliced, in one compiled function: XLA's CPU
    compile time grows with the number of random ops, and eager slicing compiles each op.
    """
    return _init_jit(key, config)


@functools.partial(jax.jit, static_argnums=1)
def _init_jit(key: jax.Array, config: ExtractorConfig) -> Params:
    c = config
    shapes = _weight_shapes(c)
    sizes = [int(np.prod(s)) for s in shapes.values()]
    flat = jax.random.normal(key, (sum(sizes),), jnp.float32)
    params: Params = {"enc": {}, "dec": {}}
    offset = 0
    for (name, shape), size in zip(shapes.items(), sizes):
        group, layer = name.split("/")
        fan_in = int(np.prod(shape[:-1]))
        w = flat[offset : offset + size].reshape(shape) / np.sqrt(fan_in)
        params[group][layer] = {"w": w, "b": jnp.zeros((shape[-1],), jnp.float32)}
        offset += size
    params["norm"] = {
        "mean": jnp.zeros((c.in_dim,), jnp.float32),
        "std": jnp.ones((c.in_dim,), jnp.float32),
    }
    return params


def config_from_params(params: Params, *, num_joints: int = 22) -> ExtractorConfig:
    """Recover the architecture from the parameter shapes (the joint count is an assumption:
    the input width 2 J F only fixes J F; pass ``num_joints`` for a skeleton other than 22)."""
    enc = params["enc"]
    in_dim, hidden = enc["in"]["w"].shape
    latent = enc["out"]["w"].shape[1]
    num_layers = sum(1 for k in enc if k.startswith("conv"))
    kernel = enc["conv0"]["w"].shape[0] if num_layers else 1
    out_dim = params["dec"]["out"]["w"].shape[1]
    per_frame = in_dim // 2
    if per_frame % num_joints:
        raise ValueError(f"extractor input width {in_dim} does not fit {num_joints} joints")
    return ExtractorConfig(
        window=int(out_dim // in_dim),
        num_joints=int(num_joints),
        feats=int(per_frame // num_joints),
        hidden=int(hidden),
        latent=int(latent),
        kernel=int(kernel),
        num_layers=int(num_layers),
    )


# ----------------------------------------------------------------------------- network


def _frame_features(windows: jax.Array, feats: int) -> jax.Array:
    """(N, W, J, F) -> (N, W, 2 J F): placed frames and their frame differences."""
    x = windows.astype(jnp.float32)
    if feats == 3:
        x = x - x[:, :1, :1, :]  # relative to the pelvis at the window's first frame
    n, w = x.shape[:2]
    x = x.reshape(n, w, -1)  # (N, W, J F)
    dx = jnp.concatenate([jnp.zeros_like(x[:, :1]), x[:, 1:] - x[:, :-1]], axis=1)
    return jnp.concatenate([x, dx], axis=-1)  # (N, W, 2 J F)


def _feature_moments(windows: np.ndarray, feats: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature mean and std over windows and frames of _frame_features, in numpy float64.
    Constant features (e.g. the first frame's pelvis, zero by construction) get std 1."""
    x = np.asarray(windows, np.float64)
    if feats == 3:
        x = x - x[:, :1, :1, :]
    x = x.reshape(x.shape[0], x.shape[1], -1)  # (N, W, J F)
    dx = np.concatenate([np.zeros_like(x[:, :1]), np.diff(x, axis=1)], axis=1)
    f = np.concatenate([x, dx], axis=-1)  # (N, W, 2 J F)
    mean, std = f.mean(axis=(0, 1)), f.std(axis=(0, 1))
    return mean, np.where(std < 1e-8, 1.0, std)


def _encode_normalised(enc: dict[str, Any], h0: jax.Array) -> jax.Array:
    """(N, W, 2JF) standardised features -> (N, D) latent."""
    h = h0 @ enc["in"]["w"] + enc["in"]["b"]  # (N, W, H)
    i = 0
    while f"conv{i}" in enc:
        conv = enc[f"conv{i}"]
        y = jax.lax.conv_general_dilated(
            h,
            conv["w"],
            window_strides=(1,),
            padding="SAME",
            dimension_numbers=("NWC", "WIO", "NWC"),
        )  # (N, W, H)
        h = h + jax.nn.gelu(y + conv["b"])
        i += 1
    std = jnp.sqrt(h.var(axis=1) + 1e-6)  # eps: finite gradients when W = 1
    pooled = jnp.concatenate([h.mean(axis=1), std], axis=-1)  # (N, 2H)
    return pooled @ enc["out"]["w"] + enc["out"]["b"]  # (N, D)


def _normalise(params: Params, windows: jax.Array, feats: int) -> jax.Array:
    f = _frame_features(windows, feats)
    return (f - params["norm"]["mean"]) / params["norm"]["std"]


@jax.jit
def _encode(params: Params, windows: jax.Array) -> jax.Array:
    feats = windows.shape[-1]
    return _encode_normalised(params["enc"], _normalise(params, windows, feats))


def _reconstruction_loss(params: Params, windows: jax.Array) -> jax.Array:
    feats = windows.shape[-1]
    target = _normalise(params, windows, feats)  # (B, W, 2JF)
    z = _encode_normalised(params["enc"], target)
    dec = params["dec"]
    h = jax.nn.gelu(z @ dec["hidden"]["w"] + dec["hidden"]["b"])
    recon = (h @ dec["out"]["w"] + dec["out"]["b"]).reshape(target.shape)
    return jnp.mean((recon - target) ** 2)


def _check_windows(windows, config: ExtractorConfig, name: str = "windows") -> np.ndarray:
    arr = np.asarray(windows)
    expected = (config.window, config.num_joints, config.feats)
    if arr.ndim != 4 or arr.shape[1:] != expected:
        raise ValueError(
            f"{name}: expected shape (N, {', '.join(map(str, expected))}) for this extractor "
            f"(window {config.window}, {'positions' if config.feats == 3 else '6D rotations'}), "
            f"got {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or inf")
    return arr


def extract(params: Params, windows, *, batch_size: int = 512) -> np.ndarray:
    """Features of motion windows. (N, W, J, F) -> (N, D) float64 numpy.

    W, J, F must be those the extractor was trained with (checked). Batches are padded
    (repeating the last window) so a few compiled shapes serve any N.
    """
    arr = np.asarray(windows)
    num_joints = arr.shape[-2] if arr.ndim == 4 else 22
    config = config_from_params(params, num_joints=num_joints)
    arr = _check_windows(arr, config)
    n = arr.shape[0]
    if n == 0:
        return np.zeros((0, config.latent), np.float64)
    # pad to batch_size, or for fewer windows to the next power of two (>= 8), so that a few
    # compiled shapes serve every N
    bs = batch_size if n >= batch_size else min(batch_size, max(8, 1 << (n - 1).bit_length()))
    out = []
    for start in range(0, n, bs):
        chunk = arr[start : start + bs].astype(np.float32)
        valid = chunk.shape[0]
        if valid < bs:  # pad to the compiled shape
            pad = np.repeat(chunk[-1:], bs - valid, axis=0)
            chunk = np.concatenate([chunk, pad], axis=0)
        out.append(np.asarray(_encode(params, jnp.asarray(chunk)))[:valid])
    return np.concatenate(out, axis=0).astype(np.float64)


# ----------------------------------------------------------------------------- training


def train_extractor(
    key: jax.Array,
    windows,
    steps: int,
    *,
    config: ExtractorConfig | None = None,
    batch_size: int = 64,
    learning_rate: float = 3e-3,
    progress: Callable[[int, float], None] | None = None,
) -> tuple[Params, np.ndarray]:
    """Train the autoencoder on real (training-set) windows.

    Training runs 50 steps per compiled call (a fori_loop), so repeated calls with the same
    shapes compile once. All windows are copied to the device once: pass a subsample (say up
    to 20k windows) of a large training set.

    Args:
      key: PRNG key, split into the init key and the seed of the batch sampler (so a key
        fixes the result).
      windows: (N, W, J, F) training windows (positions in metres or 6D).
      steps: number of Adam steps.
      config: architecture; default ExtractorConfig with window/joints/feats of ``windows``.
      batch_size: windows per step (sampled with replacement).
      learning_rate: Adam's.
      progress: optional callback(step, loss) called every 50 steps and at the end.

    Returns:
      (params, losses): trained params (normalisation statistics included) and the (steps,)
      training losses.
    """
    arr = np.asarray(windows)
    if arr.ndim != 4:
        raise ValueError(f"windows: expected (N, W, J, F), got shape {arr.shape}")
    if config is None:
        config = ExtractorConfig(window=arr.shape[1], num_joints=arr.shape[2], feats=arr.shape[3])
    arr = _check_windows(arr, config).astype(np.float32)
    if arr.shape[0] < 2:
        raise ValueError(f"windows: need at least 2 training windows, got {arr.shape[0]}")
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")

    key_init, key_batches = jax.random.split(key)
    params = init_extractor(key_init, config)
    mean, std = _feature_moments(arr, config.feats)
    # the normalisation statistics are data, not trainable
    norm = {"mean": jnp.asarray(mean, jnp.float32), "std": jnp.asarray(std, jnp.float32)}
    trainable = {"enc": params["enc"], "dec": params["dec"]}
    opt_state = jax.jit(_adam(learning_rate).init)(trainable)  # one compile, not one a leaf
    data = jnp.asarray(arr)
    bs = int(min(batch_size, arr.shape[0]))
    chunk = int(min(steps, _CHUNK))
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key_batches)).ravel().tolist())

    losses = np.zeros((steps,), np.float64)
    done = 0
    while done < steps:
        n = min(chunk, steps - done)
        # batches of this chunk, sampled with replacement on the host from a generator seeded
        # by key_batches (threefry in or around the loop costs more compile time than the
        # whole training of a small extractor)
        indices = rng.integers(0, data.shape[0], size=(chunk, bs), dtype=np.int32)
        trainable, opt_state, chunk_losses = _train_chunk(
            trainable,
            opt_state,
            norm,
            data,
            indices,
            jnp.int32(n),
            chunk=chunk,
            learning_rate=float(learning_rate),
        )
        losses[done : done + n] = np.asarray(chunk_losses)[:n]
        done += n
        if progress is not None:
            progress(done, float(losses[done - 1]))
    return {**trainable, "norm": norm}, losses


_CHUNK = 50  # steps per compiled call (progress is reported between calls)


def _adam(learning_rate: float) -> optax.GradientTransformation:
    return optax.adam(learning_rate)


@functools.partial(jax.jit, static_argnames=("chunk", "learning_rate"))
def _train_chunk(trainable, opt_state, norm, data, indices, num, *, chunk, learning_rate):
    """Run ``num`` (<= chunk) Adam steps on the batches data[indices[i]], indices (chunk, B).
    Returns (trainable, opt_state, losses (chunk,), zero past num)."""
    tx = _adam(learning_rate)

    def body(i, carry):
        trainable, opt_state, losses = carry
        batch = data[indices[i]]  # (B, W, J, F)
        loss, grads = jax.value_and_grad(
            lambda t: _reconstruction_loss({**t, "norm": norm}, batch)
        )(trainable)
        updates, opt_state = tx.update(grads, opt_state, trainable)
        return optax.apply_updates(trainable, updates), opt_state, losses.at[i].set(loss)

    losses = jnp.zeros((chunk,), jnp.float32)
    return jax.lax.fori_loop(0, num, body, (trainable, opt_state, losses))


# ----------------------------------------------------------------------------- Frechet distance


def frechet_distance(mu1, sigma1, mu2, sigma2) -> float:
    """Frechet distance between N(mu1, sigma1) and N(mu2, sigma2).

    d = |mu1 - mu2|^2 + tr(S1) + tr(S2) - 2 tr((S1^{1/2} S2 S1^{1/2})^{1/2}),

    where tr((S1 S2)^{1/2}) is computed from the eigenvalues of the symmetric PSD matrix
    S1^{1/2} S2 S1^{1/2} (same spectrum as S1 S2), so no scipy.linalg.sqrtm is needed and
    nothing complex appears. Negative eigenvalues from round-off are clipped to 0. float64.
    """
    mu1 = np.asarray(mu1, np.float64)
    mu2 = np.asarray(mu2, np.float64)
    s1 = np.asarray(sigma1, np.float64)
    s2 = np.asarray(sigma2, np.float64)
    if mu1.ndim != 1 or mu1.shape != mu2.shape:
        raise ValueError(
            f"frechet_distance: means must be (D,) and equal, got {mu1.shape}, {mu2.shape}"
        )
    d = mu1.shape[0]
    if s1.shape != (d, d) or s2.shape != (d, d):
        raise ValueError(
            f"frechet_distance: covariances must be ({d}, {d}), got {s1.shape}, {s2.shape}"
        )
    for name, a in (("mu1", mu1), ("mu2", mu2), ("sigma1", s1), ("sigma2", s2)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"frechet_distance: {name} contains NaN or inf")
    s1 = 0.5 * (s1 + s1.T)
    s2 = 0.5 * (s2 + s2.T)
    w1, v1 = np.linalg.eigh(s1)
    s1_half = (v1 * np.sqrt(np.clip(w1, 0.0, None))) @ v1.T
    m = s1_half @ s2 @ s1_half
    m = 0.5 * (m + m.T)
    tr_covmean = np.sum(np.sqrt(np.clip(np.linalg.eigvalsh(m), 0.0, None)))
    diff = mu1 - mu2
    value = float(diff @ diff + np.trace(s1) + np.trace(s2) - 2.0 * tr_covmean)
    return max(value, 0.0)


def feature_statistics(features) -> tuple[np.ndarray, np.ndarray]:
    """(N, D) -> mean (D,), unbiased covariance (D, D), float64."""
    f = np.asarray(features, np.float64)
    if f.ndim != 2 or f.shape[0] < 2:
        raise ValueError(f"features: expected (N >= 2, D), got shape {f.shape}")
    if not np.all(np.isfinite(f)):
        raise ValueError("features: contains NaN or inf")
    return f.mean(axis=0), np.atleast_2d(np.cov(f, rowvar=False))


def fid_from_features(features1, features2) -> float:
    """FID between two feature sets (N1, D) and (N2, D)."""
    mu1, s1 = feature_statistics(features1)
    mu2, s2 = feature_statistics(features2)
    if mu1.shape != mu2.shape:
        raise ValueError(f"feature sizes differ: {mu1.shape[0]} vs {mu2.shape[0]}")
    return frechet_distance(mu1, s1, mu2, s2)


def compute_fid(params: Params, real_windows, generated_windows) -> float:
    """FID between real and generated windows, both (N, W, J, F), with one extractor."""
    return fid_from_features(extract(params, real_windows), extract(params, generated_windows))


def windows_from_sequences(sequences: Sequence[Any], window: int, stride: int) -> np.ndarray:
    """Sliding windows of several sequences. list of (T_i, J, F) -> (N, W, J, F).

    Sequences shorter than ``window`` contribute nothing. Raises if none is long enough.
    """
    if window < 1 or stride < 1:
        raise ValueError(f"window and stride must be >= 1, got {window}, {stride}")
    out = []
    for i, seq in enumerate(sequences):
        s = np.asarray(seq)
        if s.ndim != 3:
            raise ValueError(f"sequence {i}: expected (T, J, F), got shape {s.shape}")
        for start in range(0, s.shape[0] - window + 1, stride):
            out.append(s[start : start + window])
    if not out:
        raise ValueError(f"no sequence has at least {window} frames")
    return np.stack(out, axis=0)


# ----------------------------------------------------------------------------- save / load


def _flatten(tree: dict, prefix: str = "") -> dict[str, np.ndarray]:
    flat: dict[str, np.ndarray] = {}
    for k, v in tree.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            flat.update(_flatten(v, name + "/"))
        else:
            flat[name] = np.asarray(v)
    return flat


def _unflatten(flat: dict[str, np.ndarray]) -> dict:
    tree: dict = {}
    for name, value in flat.items():
        node = tree
        parts = name.split("/")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = jnp.asarray(value)
    return tree


def save_extractor(
    path: str | os.PathLike,
    params: Params,
    config: ExtractorConfig | None = None,
    *,
    metadata: dict | None = None,
) -> str:
    """Write ``path`` (.npz: parameters + config JSON) and ``path`` with .json (config and
    metadata, for people). Both atomic; the .npz alone is enough to load."""
    path = os.fspath(path)
    if not path.endswith(".npz"):
        raise ValueError(f"extractor path must end with .npz, got {path!r}")
    config = config or config_from_params(params)
    if config_from_params(params, num_joints=config.num_joints) != config:
        raise ValueError(f"save_extractor: params do not match config {config}")
    info = {
        "format_version": _FORMAT_VERSION,
        "name": FID_NAME,
        "config": dataclasses.asdict(config),
        "metadata": metadata or {},
    }
    flat = _flatten(params)
    flat["__config__"] = np.asarray(json.dumps(info))
    fileio.write_npz(path, flat)
    fileio.write_text(path[:-4] + ".json", json.dumps(info, indent=2, sort_keys=True) + "\n")
    return path


def cache_extractor(path: str | os.PathLike, params: Params, *, metadata: dict | None = None,
                    say=None) -> bool:
    """save_extractor into a cache, where failing to write is not an error: on a read-only or
    full cache the extractor is used for this run only (said through ``say``). -> saved?"""
    try:
        save_extractor(path, params, metadata=metadata)
    except OSError as err:
        if say is not None:
            say(f"[fid] cannot cache the extractor at {path} ({type(err).__name__}: "
                f"{err.strerror or err}); using it for this run only (set BODIFF_CACHE to a "
                "writable folder to keep it)")
        return False
    return True


def load_extractor(path: str | os.PathLike) -> tuple[Params, ExtractorConfig]:
    """Read an extractor written by save_extractor -> (params, config)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no FID extractor at {path}")
    try:
        fileio.check_array_file(path)
        with np.load(path, allow_pickle=False) as z:
            flat = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path}: not a readable .npz ({err})") from err
    if "__config__" not in flat:
        raise ValueError(f"{path}: missing '__config__' (not written by save_extractor)")
    info = json.loads(str(flat.pop("__config__")))
    if info.get("format_version") != _FORMAT_VERSION:
        raise ValueError(f"{path}: unsupported format_version {info.get('format_version')}")
    config = ExtractorConfig(**info["config"])
    params = _unflatten(flat)
    try:
        derived = config_from_params(params, num_joints=config.num_joints)
    except KeyError as err:
        raise ValueError(f"{path}: missing parameter group {err}") from err
    if derived != config:
        raise ValueError(f"{path}: parameter shapes do not match the stored config {config}")
    return params, config
