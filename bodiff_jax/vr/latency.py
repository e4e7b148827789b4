"""Running per-frame timings of a stream (milliseconds): recent and overall mean and p95.

Memory stays bounded however long the stream runs: the recent window is a fixed-length deque,
the overall figures a count, a sum and a histogram of log-spaced bins (p95 to within a bin,
under 1 % relative)."""

from __future__ import annotations

import collections
import math

import numpy as np

# Overall-p95 histogram: 2400 log-spaced bins from 1e-3 ms to 1e5 ms (each bin 0.77 % wide).
_EDGES = np.geomspace(1e-3, 1e5, 2401)


class _Overall:
    """Count, sum and a log histogram of the values (bounded memory)."""

    def __init__(self):
        self.n, self.total = 0, 0.0
        self.hist = np.zeros(_EDGES.size + 1, np.int64)  # [under, bins..., over]

    def add(self, v: float) -> None:
        self.n += 1
        self.total += v
        self.hist[int(np.searchsorted(_EDGES, v, side="right"))] += 1

    def stats(self) -> tuple[float, float]:
        if not self.n:
            return math.nan, math.nan
        rank = 0.95 * self.n
        i = int(np.searchsorted(np.cumsum(self.hist), rank, side="left"))
        lo = _EDGES[max(i - 1, 0)]
        hi = _EDGES[min(i, _EDGES.size - 1)]
        return self.total / self.n, float(math.sqrt(lo * hi))  # the bin's geometric middle


class LatencyMeter:
    """Running per-frame timings (ms): mean and p95 over the last `window` frames and overall."""

    def __init__(self, window: int = 600):
        self.recent: dict[str, collections.deque] = {}
        self.overall: dict[str, _Overall] = {}
        self.window = window

    def add(self, **ms: float) -> None:
        """Adds one frame's timings, name=milliseconds."""
        for k, v in ms.items():
            self.recent.setdefault(k, collections.deque(maxlen=self.window)).append(v)
            self.overall.setdefault(k, _Overall()).add(float(v))

    @staticmethod
    def stats(values) -> tuple[float, float]:
        """(mean, p95) of a sequence of milliseconds; (nan, nan) when empty."""
        a = np.asarray(values, np.float64)
        return (float(a.mean()), float(np.percentile(a, 95))) if a.size else (math.nan, math.nan)

    def line(self, frame: int) -> str:
        """One line of the running mean / p95 of each timing."""
        parts = []
        for k, dq in self.recent.items():
            mean, p95 = self.stats(dq)
            parts.append(f"{k} {dq[-1]:.1f} ms (mean {mean:.1f}, p95 {p95:.1f})")
        return f"frame {frame}: " + " | ".join(parts) + f" over the last {len(dq)} frames"

    def summary(self) -> dict[str, dict[str, float]]:
        """Overall mean (exact) and p95 (to within a histogram bin) and frame count per key."""
        out = {}
        for k, o in self.overall.items():
            mean, p95 = o.stats()
            out[k] = {"mean_ms": mean, "p95_ms": p95, "frames": o.n}
        return out
