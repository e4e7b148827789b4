"""Running per-frame timings of a stream (milliseconds): recent and overall mean and p95."""

from __future__ import annotations

import collections
import math

import numpy as np


class LatencyMeter:
    """Running per-frame timings (ms): mean and p95 over the last `window` frames and overall."""

    def __init__(self, window: int = 600):
        self.recent: dict[str, collections.deque] = {}
        self.all: dict[str, list[float]] = {}
        self.window = window

    def add(self, **ms: float) -> None:
        for k, v in ms.items():
            self.recent.setdefault(k, collections.deque(maxlen=self.window)).append(v)
            self.all.setdefault(k, []).append(v)

    @staticmethod
    def stats(values) -> tuple[float, float]:
        a = np.asarray(values, np.float64)
        return (float(a.mean()), float(np.percentile(a, 95))) if a.size else (math.nan, math.nan)

    def line(self, frame: int) -> str:
        parts = []
        for k, dq in self.recent.items():
            mean, p95 = self.stats(dq)
            parts.append(f"{k} {dq[-1]:.1f} ms (mean {mean:.1f}, p95 {p95:.1f})")
        return f"frame {frame}: " + " | ".join(parts) + f" over the last {len(dq)} frames"

    def summary(self) -> dict[str, dict[str, float]]:
        return {k: dict(zip(("mean_ms", "p95_ms"), self.stats(v)), frames=len(v))
                for k, v in self.all.items()}
