"""Seeded random training windows over a prepared split, gathered in one vectorized step.

The official trainer draws a sequence, then a random 41-frame window inside it; sequences with
fewer than 41 prepared frames (42 original frames) never give a window. We do the same:
each batch picks ``batch_size`` sequences uniformly among those with at least one window, then
a start uniformly among that sequence's valid starts (``mode="sequence"``, the default), or
starts uniformly over all valid windows of the split (``mode="frame"``).

Batch ``k`` is drawn from ``Generator(PCG64(SeedSequence([seed, k])))``, so the sampler's whole
state is ``(seed, batch_index)``: save it with a checkpoint, restore it, and the continuation is
identical; any batch can be recomputed on its own (``sampler.batch(k)``).

The gather is index arithmetic: ``rows = starts[:, None] + arange(W)``, then one ``np.take``
per array, no Python loop per sample.

``augment=AugmentConfig(...)`` (bodiff_jax.data.augment; off by default) augments every window:
random yaw, left/right mirroring, time stretch, tracker noise and dropouts. Its windows are
drawn with one frame of context before them (and a longer span for the stretch), so a
sequence needs ``augment.span(W)`` frames to give one; the fields are then recomputed from
the augmented motion by FK on the split's own skeleton (estimated from its frames), and the
augmentation's random numbers come from ``SeedSequence([seed, k, 1])``: still a pure
function of ``(seed, batch_index)``.

``shard=(i, n)``: this process's share of a global batch split over ``n`` processes. The
windows of batch ``k`` are drawn for the whole ``batch_size`` (the global batch) from
``(seed, k)`` and process ``i`` takes rows ``i * B / n`` to ``(i + 1) * B / n``, so the global
batch is the same whatever the number of processes (one process with 2 devices, two with one
each). Augmented windows draw their augmentation per share (``SeedSequence([seed, k, 1, i,
n])`` when ``n > 1``): the windows stay the same, the augmentation's random numbers depend on
the number of processes.

``Prefetcher(sampler)`` draws the next batches in a background thread (what training uses
when the windows are augmented); its batches and state are the sampler's own.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from bodiff_jax.data.augment import AugmentConfig, augment_motion, estimate_offsets
from bodiff_jax.geometry.geometry_np import matrix_to_axis_angle, matrix_to_sixd
from bodiff_jax.geometry.skeleton import HEAD

DEFAULT_WINDOW = 41
FIELDS = ("x0", "sparse", "positions", "pose_aa", "head_global", "trans")
MODES = ("sequence", "frame")


def window_starts(offsets: np.ndarray, window: int) -> np.ndarray:
    """All valid global start rows of windows of ``window`` frames.

    offsets: (S + 1,) int sequence boundaries (sequence s = rows offsets[s]:offsets[s+1]).
    Returns (num_windows,) int64, sequences with fewer than ``window`` frames contribute none.
    """
    offsets = np.asarray(offsets, dtype=np.int64)
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    counts = np.maximum(np.diff(offsets) - window + 1, 0)  # (S,) starts per sequence
    seq = np.repeat(np.arange(counts.size), counts)
    first = np.repeat(np.cumsum(counts) - counts, counts)
    return offsets[:-1][seq] + (np.arange(seq.size) - first)


def sequence_window_counts(offsets: np.ndarray, window: int) -> np.ndarray:
    """(S,) number of valid window starts per sequence (0 for sequences shorter than window)."""
    return np.maximum(np.diff(np.asarray(offsets, dtype=np.int64)) - window + 1, 0)


class WindowSampler:
    """Random windows of a :class:`~bodiff_jax.data.splits.PreparedSplit`.

    ``next()`` returns (x0 (B, W, 22, 6), sparse (B, W, 54)) float32 numpy arrays, plus the
    other ``fields`` asked for, in that order (e.g. ``fields=("x0", "sparse", "positions")``).
    """

    def __init__(
        self,
        split: Any,
        *,
        window: int = DEFAULT_WINDOW,
        batch_size: int,
        seed: int,
        fields: Sequence[str] = ("x0", "sparse"),
        mode: str = "sequence",
        in_memory: bool = False,
        augment: AugmentConfig | None = None,
        offsets: np.ndarray | None = None,
        shard: tuple[int, int] = (0, 1),
    ):
        """offsets: the (22, 3) rest offsets of the split's skeleton, for augmentation
        (None: estimated from the split's first frames). shard (index, count): give this
        share of each batch of `batch_size` windows (see the module docstring)."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        index, count = (int(v) for v in shard)
        if count < 1 or not 0 <= index < count:
            raise ValueError(f"shard must be (index, count) with 0 <= index < count, got {shard}")
        if batch_size % count:
            raise ValueError(f"batch_size {batch_size} does not split into {count} equal shares")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        unknown = [f for f in fields if f not in FIELDS]
        if unknown:
            raise ValueError(f"unknown fields {unknown}; expected some of {FIELDS}")
        rest_offsets = offsets  # (the name is reused below for sequence boundaries)
        if augment is not None and not isinstance(augment, AugmentConfig):
            raise TypeError(f"augment must be an AugmentConfig, got {type(augment).__name__}")
        self.augment = augment if augment is not None and augment.active else None
        self.window = int(window)
        self.batch_size = int(batch_size)  # of the global batch (all shares)
        self.shard = (index, count)
        self.shard_size = self.batch_size // count  # rows of this share: what batch() gives
        self.seed = int(seed)
        self.fields = tuple(fields)
        self.mode = mode
        self.batch_index = 0
        offsets = np.asarray(split.offsets, dtype=np.int64)
        self._span = self.window if self.augment is None else self.augment.span(self.window)
        counts = sequence_window_counts(offsets, self._span)
        valid = np.flatnonzero(counts)
        if valid.size == 0:
            lengths = np.diff(offsets)
            longest = int(lengths.max()) if lengths.size else 0
            raise ValueError(
                f"no sequence of the split has {self._span} frames (longest {longest}, "
                f"{lengths.size} sequences): no training windows"
                + (" (augmented windows need one frame before them and the stretch's span)"
                   if self.augment else "")
            )
        self._seq_first = offsets[:-1][valid]  # (S_valid,) first row of each valid sequence
        self._seq_count = counts[valid]  # (S_valid,) starts per valid sequence
        self._cum = np.cumsum(self._seq_count)  # for mode="frame"
        self.num_sequences = int(valid.size)
        self.num_windows = int(self._cum[-1])
        self._arrays = {}
        needed = set(self.fields) | ({"x0", "trans"} if self.augment else set())
        for f in needed:
            arr = getattr(split, f)
            self._arrays[f] = np.asarray(arr) if in_memory else arr
        self._ar = np.arange(self._span, dtype=np.int64)
        self.offsets = None
        if self.augment is not None:
            if rest_offsets is None:
                first = slice(0, min(64, int(offsets[-1])))
                rest_offsets = estimate_offsets(
                    split.x0[first], split.positions[first], split.trans[first]
                )
            self.offsets = np.asarray(rest_offsets, np.float64).reshape(22, 3)

    # ----------------------------------------------------------------- state
    def state(self) -> dict[str, int]:
        """The sampler's checkpointable state: {'seed', 'batch_index'}."""
        return {"seed": self.seed, "batch_index": self.batch_index}

    def restore(self, state: Mapping[str, Any]) -> None:
        """Continues from a `state()` (ValueError if it was made with another seed)."""
        seed = int(np.asarray(state["seed"]))
        if seed != self.seed:
            raise ValueError(f"state is for seed {seed}, this sampler has seed {self.seed}")
        self.batch_index = int(np.asarray(state["batch_index"]))

    # ----------------------------------------------------------------- drawing
    def starts(self, batch_index: int) -> np.ndarray:
        """(shard_size,) int64 global start rows of this share of batch ``batch_index`` (pure
        in (seed, index, shard))."""
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, batch_index])))
        if self.mode == "sequence":
            seq = rng.integers(0, self.num_sequences, size=self.batch_size)
            local = rng.integers(0, self._seq_count[seq])  # per-element upper bound
            starts = self._seq_first[seq] + local
        else:
            k = rng.integers(0, self.num_windows, size=self.batch_size)  # global window id
            seq = np.searchsorted(self._cum, k, side="right")
            starts = self._seq_first[seq] + (k - (self._cum[seq] - self._seq_count[seq]))
        first = self.shard[0] * self.shard_size
        return starts[first:first + self.shard_size]

    def batch(self, batch_index: int) -> tuple[np.ndarray, ...]:
        """The batch with this index (does not move the sampler)."""
        if self.augment is not None:
            return self._augmented(batch_index)
        rows = (self.starts(batch_index)[:, None] + self._ar).ravel()  # (B * W,)
        shape = (self.shard_size, self.window)
        return tuple(
            np.asarray(np.take(self._arrays[f], rows, axis=0), dtype=np.float32).reshape(
                shape + self._arrays[f].shape[1:]
            )  # (B, W, ...)
            for f in self.fields
        )

    def _augmented(self, batch_index: int) -> tuple[np.ndarray, ...]:
        rows = (self.starts(batch_index)[:, None] + self._ar).ravel()  # (B * S,)
        shape = (self.shard_size, self._span)
        x0 = np.asarray(np.take(self._arrays["x0"], rows, axis=0), np.float32)
        trans = np.asarray(np.take(self._arrays["trans"], rows, axis=0), np.float32)
        root = trans.reshape(shape + (3,)) + self.offsets[0].astype(np.float32)  # root joint
        words = [self.seed, batch_index, 1] + (list(self.shard) if self.shard[1] > 1 else [])
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(words)))
        # FK of the whole body only when its positions (or the head pose) are asked for
        whole = {"positions", "head_global"} & set(self.fields)
        m = augment_motion(rng, x0.reshape(shape + (22, 6)), root, self.offsets, self.augment,
                           self.window, joints=None if whole else ())
        win = slice(1, None)  # frame 0 is the one before the window
        out = {}
        for f in self.fields:
            if f == "x0":
                out[f] = matrix_to_sixd(m["local"][:, win])
            elif f == "sparse":
                out[f] = m["sparse"]
            elif f == "positions":
                out[f] = m["positions"][:, win]
            elif f == "trans":
                out[f] = m["root"][:, win] - self.offsets[0]
            elif f == "pose_aa":
                out[f] = matrix_to_axis_angle(m["local"][:, win])
            else:  # head_global
                head = np.zeros(m["root"][:, win].shape[:2] + (4, 4))
                head[..., :3, :3] = m["global"][:, win, HEAD]
                head[..., :3, 3] = m["positions"][:, win, HEAD]
                head[..., 3, 3] = 1.0
                out[f] = head
        return tuple(np.asarray(out[f], dtype=np.float32) for f in self.fields)

    def next(self) -> tuple[np.ndarray, ...]:
        """The next batch, one (B, W, ...) float32 array a field (x0 (B, W, 22, 6), sparse
        (B, W, 54), ...); advances batch_index."""
        out = self.batch(self.batch_index)
        self.batch_index += 1
        return out

    def __iter__(self):
        return self

    def __next__(self) -> tuple[np.ndarray, ...]:
        return self.next()


class Prefetcher:
    """The sampler's next batches drawn `depth` ahead in one background thread, so that the
    host-side augmentation (tens of ms a batch of 64) runs while the device trains. The
    batches and the sampler's state are those of `sampler.next()` (batch k is a pure function
    of (seed, k); the state moves only when a batch is taken), so a checkpoint's data state
    and a resumed run are the same with and without it."""

    def __init__(self, sampler: WindowSampler, depth: int = 2):
        self.sampler, self.depth = sampler, depth
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="bodiff-batches")
        self._futures: dict[int, Any] = {}

    def next(self) -> tuple[np.ndarray, ...]:
        """The sampler's next batch, made ahead in the background thread (same order and
        values as WindowSampler.next)."""
        k = self.sampler.batch_index
        for j in range(k, k + self.depth + 1):
            if j not in self._futures:
                self._futures[j] = self._pool.submit(self.sampler.batch, j)
        for j in [j for j in self._futures if j < k]:  # (the sampler was moved back)
            self._futures.pop(j).cancel()
        out = self._futures.pop(k).result()
        self.sampler.batch_index = k + 1
        return out

    def close(self) -> None:
        """Stops the background thread (pending batches are dropped)."""
        self._pool.shutdown(wait=True, cancel_futures=True)
