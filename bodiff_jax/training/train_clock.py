"""The training clock: the time budget's plan and the snapshots at clock marks.

`train_and_evaluate` (bodiff_jax.training.train) keeps one clock a run: seconds of training that start
after the first step has compiled and run and stop during evaluation and checkpointing.
`BudgetPlan` turns a `TrainConfig.time_budget_s` into the number of steps that fit (measured
again at `REESTIMATE_AT`), `Snapshots` saves the state when the clock passes each
`TrainConfig.snapshot_at_s` mark.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

from bodiff_jax.training import checkpoint as ckpt_lib
from bodiff_jax.io import fileio
from bodiff_jax.config import TrainConfig

MEASURE_STEPS = 20  # steps a time budget times before it fixes its schedule
MIN_STEPS = 100  # a run shorter than this is reported as too short to train a model
# fractions of the budget at which the schedule's length is measured again, from the steps
# since the previous estimate (the first steps after compilation run slower than the rest:
# measured on the demo's BoDiffusion, 5.7 steps/s over the first 20 against 6.3 over the run, so a
# single early estimate ended a 1,200 s run after 1,050 s)
REESTIMATE_AT = (0.1, 0.3)


class BudgetPlan:
    """The clock of a time-budgeted run (tc.time_budget_s seconds of training).

    The clock starts when the first step of this run has finished (data ready, step
    compiled) and stops during evaluation and checkpointing. After MEASURE_STEPS steps (or a
    tenth of the budget, whichever comes first) the measured step time gives the number of
    steps that fit (capped at num_steps); the lr schedule is then laid over that many steps,
    its warm-up shortened to at most a tenth of them. At the fractions REESTIMATE_AT of the
    budget the steps that fit are estimated again from the step time since the previous
    estimate (the warm-up stays as first fixed), so the schedule ends at the budget. Until
    the first estimate the schedule is the configured one (num_steps, warmup_steps)."""

    def __init__(self, tc: TrainConfig, step: int):
        self.tc = tc
        self.budget = float(tc.time_budget_s)
        self.total_steps = tc.num_steps
        self.warmup_steps = tc.warmup_steps
        self.t0: float | None = None
        self.step0 = step
        self.paused = 0.0
        self.step_s: float | None = None
        self.estimates = 0  # how many times the schedule was fixed
        self.last: tuple[float, int] | None = None  # (elapsed, step) of the last estimate

    def start(self, now: float, step: int) -> None:
        self.t0, self.step0, self.paused = now, step, 0.0

    def pause(self, seconds: float) -> None:
        self.paused += seconds

    def elapsed(self, now: float) -> float:
        return 0.0 if self.t0 is None else now - self.t0 - self.paused

    def out_of_time(self, now: float) -> bool:
        return self.t0 is not None and self.elapsed(now) >= self.budget

    def wants_estimate(self, now: float, step: int) -> bool:
        if self.t0 is None or step <= self.step0:
            return False
        if not self.estimates:
            return (step - self.step0 >= MEASURE_STEPS
                    or self.elapsed(now) >= 0.1 * self.budget)
        k = self.estimates - 1  # re-estimates done so far
        return (k < len(REESTIMATE_AT) and step > self.last[1]
                and self.elapsed(now) >= REESTIMATE_AT[k] * self.budget)

    def estimate(self, now: float, step: int) -> tuple[int, int]:
        """(total_steps, warmup_steps) of the schedule from here on."""
        elapsed = self.elapsed(now)
        if self.last is None:
            self.step_s = elapsed / (step - self.step0)
        else:  # the rate since the previous estimate: past the slow first steps
            self.step_s = (elapsed - self.last[0]) / max(step - self.last[1], 1)
        left = max(self.budget - elapsed, 0.0)
        fits = step + int(0.98 * left / self.step_s)  # 2% slack: the run ends on its schedule
        self.total_steps = max(step, min(self.tc.num_steps, fits))
        if not self.estimates:
            self.warmup_steps = min(self.tc.warmup_steps, -(-self.total_steps // 10))
        self.estimates += 1
        self.last = (elapsed, step)
        return self.total_steps, self.warmup_steps


SNAPSHOTS_DIR = "snapshots"
SNAPSHOT_JSON = "snapshot.json"


def snapshot_name(mark: float) -> str:
    """The folder name of a snapshot mark: 60 -> "60s", 2.5 -> "2.5s"."""
    return f"{float(mark):g}s"


def read_snapshot(path: str | os.PathLike) -> dict | None:
    """The snapshot.json of `workdir/snapshots/<mark>s/` (None when there is none: not a
    finished snapshot)."""
    try:
        return json.loads((Path(path) / SNAPSHOT_JSON).read_text())
    except (OSError, ValueError):
        return None


class Snapshots:
    """train.snapshot_at_s: the state saved when the training clock first passes each mark.

    The clock is the time budget's when there is one (the same seconds), else its own with
    the same rules: it starts when the first step of this run has finished and stops while
    evaluating, checkpointing and saving snapshots. A snapshot is a one-step checkpoint
    store, `workdir/snapshots/<mark>s/<step>/`, plus `snapshot.json`, written in a scratch
    folder and renamed into place (a kill leaves no half snapshot). On resume, a mark whose
    snapshot was taken at or before the resumed step is kept (not saved again); one taken
    after it (by a killed run, past its last checkpoint), or saved at a run's end before its
    mark was reached, is replaced when its mark is passed again or the run ends. The
    seconds are those of the run that saved the snapshot (a resumed run's clock, like its
    time budget, starts again at 0; snapshot.json names the step the run started from)."""

    def __init__(self, tc: TrainConfig, workdir: Path, step: int, lead: bool):
        self.root = workdir / SNAPSHOTS_DIR
        self.lead = lead
        self.t0: float | None = None
        self.paused = 0.0
        self.started_at_step = step
        self.pending = []
        for mark in tc.snapshot_at_s:
            meta = read_snapshot(self.root / snapshot_name(mark))
            if (meta is None or int(meta.get("step", -1)) > step
                    or not meta.get("reached", False)):
                self.pending.append(float(mark))

    def start(self, now: float) -> None:
        self.t0, self.paused = now, 0.0

    def pause(self, seconds: float) -> None:
        self.paused += seconds

    def elapsed(self, now: float) -> float:
        return 0.0 if self.t0 is None else now - self.t0 - self.paused

    def due(self, now: float) -> bool:
        return bool(self.pending) and self.t0 is not None and self.elapsed(now) >= self.pending[0]

    def save(self, marks: list[float], step: int, state, lr: float, seconds: float,
             reached: bool, save_fn) -> float:
        """Saves `state` as the snapshot of every mark in `marks`; returns the seconds spent."""
        t0 = time.monotonic()
        for mark in marks:
            name = snapshot_name(mark)
            final = self.root / name
            tmp = self.root / f".{name}.tmp"
            if self.lead:
                self.root.mkdir(parents=True, exist_ok=True)
                if tmp.exists():
                    shutil.rmtree(tmp)
            store = ckpt_lib.CheckpointStore(tmp, keep=1)
            try:
                save_fn(store, step, state)
            finally:
                store.close()
            if self.lead:
                fileio.write_json(tmp / SNAPSHOT_JSON, {
                    "mark_s": mark, "train_s": round(seconds, 3), "step": int(step),
                    "lr": lr, "reached": reached, "run_started_at_step": self.started_at_step,
                    "checkpoint": str(int(step))})
                fileio.replace_dir(tmp, final)
                print(f"[train] snapshot {name}: step {step} after {seconds:.1f} s of "
                      f"training{'' if reached else ' (the run ended before this mark)'} "
                      f"-> {final}", flush=True)
            self.pending.remove(mark)
        return time.monotonic() - t0
