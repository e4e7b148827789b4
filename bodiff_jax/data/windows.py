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
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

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
    ):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        unknown = [f for f in fields if f not in FIELDS]
        if unknown:
            raise ValueError(f"unknown fields {unknown}; expected some of {FIELDS}")
        self.window = int(window)
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.fields = tuple(fields)
        self.mode = mode
        self.batch_index = 0
        offsets = np.asarray(split.offsets, dtype=np.int64)
        counts = sequence_window_counts(offsets, self.window)
        valid = np.flatnonzero(counts)
        if valid.size == 0:
            lengths = np.diff(offsets)
            longest = int(lengths.max()) if lengths.size else 0
            raise ValueError(
                f"no sequence of the split has {self.window} frames (longest {longest}, "
                f"{lengths.size} sequences): no training windows"
            )
        self._seq_first = offsets[:-1][valid]  # (S_valid,) first row of each valid sequence
        self._seq_count = counts[valid]  # (S_valid,) starts per valid sequence
        self._cum = np.cumsum(self._seq_count)  # for mode="frame"
        self.num_sequences = int(valid.size)
        self.num_windows = int(self._cum[-1])
        self._arrays = {}
        for f in self.fields:
            arr = getattr(split, f)
            self._arrays[f] = np.asarray(arr) if in_memory else arr
        self._ar = np.arange(self.window, dtype=np.int64)

    # ----------------------------------------------------------------- state
    def state(self) -> dict[str, int]:
        return {"seed": self.seed, "batch_index": self.batch_index}

    def restore(self, state: Mapping[str, Any]) -> None:
        seed = int(np.asarray(state["seed"]))
        if seed != self.seed:
            raise ValueError(f"state is for seed {seed}, this sampler has seed {self.seed}")
        self.batch_index = int(np.asarray(state["batch_index"]))

    # ----------------------------------------------------------------- drawing
    def starts(self, batch_index: int) -> np.ndarray:
        """(B,) int64 global start rows of batch ``batch_index`` (pure in (seed, index))."""
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, batch_index])))
        if self.mode == "sequence":
            seq = rng.integers(0, self.num_sequences, size=self.batch_size)
            local = rng.integers(0, self._seq_count[seq])  # per-element upper bound
            return self._seq_first[seq] + local
        k = rng.integers(0, self.num_windows, size=self.batch_size)  # global window id
        seq = np.searchsorted(self._cum, k, side="right")
        return self._seq_first[seq] + (k - (self._cum[seq] - self._seq_count[seq]))

    def batch(self, batch_index: int) -> tuple[np.ndarray, ...]:
        """The batch with this index (does not move the sampler)."""
        rows = (self.starts(batch_index)[:, None] + self._ar).ravel()  # (B * W,)
        shape = (self.batch_size, self.window)
        return tuple(
            np.asarray(np.take(self._arrays[f], rows, axis=0), dtype=np.float32).reshape(
                shape + self._arrays[f].shape[1:]
            )  # (B, W, ...)
            for f in self.fields
        )

    def next(self) -> tuple[np.ndarray, ...]:
        out = self.batch(self.batch_index)
        self.batch_index += 1
        return out

    def __iter__(self):
        return self

    def __next__(self) -> tuple[np.ndarray, ...]:
        return self.next()
