"""A training run's metrics log: workdir/metrics.jsonl (one JSON record a line) and, when
tensorboardX is installed, TensorBoard events under workdir/tb; written by process 0 only.
A resumed run first drops the records a killed run wrote after its last checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

from bodiff_jax.io import fileio


def truncate_metrics(path: Path, step: int) -> int:
    """Keeps the records of metrics.jsonl up to `step` (the step training resumes from), so
    that the steps redone after a resume appear once; a torn last line (a kill mid-write) goes
    too. Rewritten atomically; returns the number of records dropped."""
    if not path.exists():
        return 0
    kept, dropped = [], 0
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            try:
                rec = json.loads(line)
                ok = isinstance(rec, dict) and int(rec["step"]) <= step and line.endswith("\n")
            except (ValueError, KeyError, TypeError):
                ok = False
            if ok:
                kept.append(line)
            else:
                dropped += 1
    if dropped:
        fileio.write_text(path, "".join(kept))
    return dropped


class MetricsLogger:
    """metrics.jsonl + TensorBoard (process 0 only). resume_step: records after it (written by
    a run killed before its next checkpoint) are dropped from metrics.jsonl first.
    `tensorboard` says whether TensorBoard events are written, and why not."""

    def __init__(self, workdir: Path, enabled: bool, resume_step: int = 0):
        self.enabled = enabled
        self._jsonl = None
        self._tb = None
        self.tensorboard = "TensorBoard: off (not process 0)"
        if not enabled:
            return
        truncate_metrics(workdir / "metrics.jsonl", resume_step)
        self._jsonl = open(workdir / "metrics.jsonl", "a")  # noqa: SIM115 - closed in close()
        try:
            from tensorboardX import SummaryWriter

            # events after the resumed step (a killed run's) are purged as well
            self._tb = SummaryWriter(logdir=str(workdir / "tb"), purge_step=resume_step + 1)
            self.tensorboard = (f"TensorBoard: on (events in {workdir / 'tb'}; view with "
                                f"`tensorboard --logdir {workdir / 'tb'}`)")
        except ImportError:  # TensorBoard is optional
            self._tb = None
            self.tensorboard = ("TensorBoard: off (tensorboardX is not installed: pip install "
                                "'bodiff-jax[tensorboard]'); metrics go to metrics.jsonl")

    def write(self, step: int, metrics: dict[str, float]) -> None:
        if not self.enabled:
            return
        self._jsonl.write(json.dumps({"step": step, **metrics}) + "\n")
        self._jsonl.flush()
        if self._tb is not None:
            for k, v in metrics.items():
                self._tb.add_scalar(k, v, step)
            self._tb.flush()

    def close(self) -> None:
        if self._jsonl is not None:
            self._jsonl.close()
        if self._tb is not None:
            self._tb.close()
