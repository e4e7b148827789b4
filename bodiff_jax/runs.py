"""Train-or-reuse, evaluation and table helpers shared by `bodiff demo` and the experiment
scripts (experiments/): a model trained in a workdir is reused unless asked to retrain, the
trainer's console output is filtered to its "[...]" lines (the whole log is kept), and
results become Markdown tables.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import shutil
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from bodiff_jax import checkpoint as ckpt_lib
from bodiff_jax import evaluate as E
from bodiff_jax import machine
from bodiff_jax import train as train_lib
from bodiff_jax.data.splits import open_split
from bodiff_jax.eval_report import EvalResult
from bodiff_jax.metrics import metrics_markdown

__all__ = [
    "evaluate_model",
    "fid_extractor",
    "fmt",
    "machine_info",
    "published_markdown",
    "say",
    "simple_table",
    "train_or_load",
    "training_output",
]


def say(msg: str, args=None) -> None:
    """A progress line on stderr (silent when args.quiet)."""
    if args is None or not getattr(args, "quiet", False):
        print(msg, file=sys.stderr, flush=True)


class _TrainStdout(io.TextIOBase):
    """stdout during training: everything to a log file, only "[...]" lines to the console
    (the trainer prints its whole resolved config first; the log keeps it)."""

    def __init__(self, log, console):
        self.log, self.console, self.buf = log, console, ""

    def write(self, s: str) -> int:
        self.log.write(s)
        self.buf += s
        while "\n" in self.buf:
            line, self.buf = self.buf.split("\n", 1)
            if line.startswith("["):
                self.console.write(line + "\n")
                self.console.flush()
        return len(s)

    def flush(self) -> None:
        self.log.flush()


@contextlib.contextmanager
def training_output(workdir: Path) -> Iterator[None]:
    workdir.mkdir(parents=True, exist_ok=True)
    with (open(workdir / "train_stdout.log", "a", encoding="utf-8") as log,
          contextlib.redirect_stdout(_TrainStdout(log, sys.stdout))):
        yield


def _has_checkpoint(workdir: Path) -> bool:
    try:
        ckpt_lib.find_checkpoint_dir(workdir)
        return True
    except FileNotFoundError:
        return False


def _last_loss(workdir: Path) -> float | None:
    try:
        lines = (workdir / "metrics.jsonl").read_text().splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if "loss" in rec:
            return float(rec["loss"])
    return None


def train_or_load(config, workdir: str | os.PathLike, *, retrain: bool = False,
                  label: str | None = None, progress: bool = True):
    """(EMA params, config, info) of `config` trained in `workdir`; a model already trained
    there (a committed checkpoint) is loaded instead unless `retrain` (then the old
    checkpoints are removed first). info: steps, seconds, final_loss, reused."""
    workdir = Path(workdir)
    label = label or config.name

    def log(msg: str) -> None:
        if progress:
            say(msg)

    if _has_checkpoint(workdir) and not retrain:
        params, saved, step_dir = E.load_model(workdir)
        if saved.model == config.model and saved.data.window == config.data.window:
            log(f"[train] {label}: reusing the model in {step_dir} (--retrain to train again)")
            return params, saved, {"steps": int(step_dir.name), "seconds": None,
                                   "final_loss": _last_loss(workdir), "reused": True}
        log(f"[train] {label}: {workdir} holds a different model; training a new one")
        retrain = True
    if retrain and (workdir / "checkpoints").exists():
        shutil.rmtree(workdir / "checkpoints")
        for f in ("metrics.jsonl",):
            if (workdir / f).exists():
                (workdir / f).unlink()
    budget = config.train.time_budget_s
    what = f"up to {budget:.0f} s" if budget else f"{config.train.num_steps} steps"
    log(f"[train] {label}: training for {what} in {workdir}")
    t0 = time.monotonic()
    if not progress:
        config = dataclasses.replace(config, train=dataclasses.replace(config.train,
                                                                       progress_bar=False))
    with training_output(workdir):
        state = train_lib.train_and_evaluate(config, workdir)
    seconds = time.monotonic() - t0
    info = {"steps": int(state.step), "seconds": round(seconds, 1),
            "final_loss": _last_loss(workdir), "reused": False}
    loss = info["final_loss"]
    log(f"[train] {label}: {info['steps']} steps in {seconds:.0f} s"
        + (f", final loss {loss:.4f}" if loss is not None else ""))
    return state.ema_params, config, info


# ---------------------------------------------------------------------------------------------
# Evaluation


def fid_extractor(data: Path, options: E.EvalOptions, *, progress: bool = True):
    """The cached FID extractor for the data's training split (None when options.fid is off
    or there is no training split)."""
    if not options.fid:
        return None
    try:
        train = open_split(data, "train")
        params, _ = E.fid_extractor_for(
            train, steps=options.fid_steps, window=options.fid_window,
            stride=options.fid_stride, max_windows=options.fid_max_train_windows,
            seed=options.seed, progress=progress)
    except ValueError as err:  # no training split, or no sequence as long as a window
        say(f"[fid] cannot train the FID extractor on {data} ({err}): FID skipped")
        return None
    return params


def evaluate_model(params, config, data: Path, options: E.EvalOptions, *, method: str,
                   extractor=None, split: str = "test", keep_predictions=False,
                   progress: bool = True) -> EvalResult:
    """evaluate.evaluate_split of one trained model on data/split (default skeleton FK)."""
    test = open_split(data, split)
    return E.evaluate_split(E.make_predictor(params, config, options), test, method=method,
                            options=options, fid_extractor=extractor,
                            keep_predictions=keep_predictions, progress=progress)


# ---------------------------------------------------------------------------------------------
# Tables and results


def published_markdown(rows: Mapping[Any, Mapping[str, float]], columns: Sequence[str], *,
                       header: str = "Published") -> str:
    # the paper's FID used another extractor: never label it like ours
    renamed = {str(k): {("FID (paper)" if c == "fid" else c): x for c, x in v.items()}
               for k, v in rows.items()}
    cols = ["FID (paper)" if c == "fid" else c for c in columns]
    return metrics_markdown(renamed, cols, method_header=header)


def simple_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A Markdown table of already formatted cells (first column left-aligned)."""
    lines = ["| " + " | ".join(map(str, headers)) + " |",
             "|" + "|".join(["---"] + ["---:"] * (len(headers) - 1)) + "|"]
    lines += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def fmt(value, decimals: int = 2) -> str:
    """A number for a table cell ("-" for None)."""
    if value is None:
        return "-"
    if isinstance(value, int):
        return f"{value:,}"
    return f"{float(value):.{decimals}f}"


def machine_info() -> str:
    """CPU model, cores, load and JAX backend (timings belong with the machine)."""
    return machine.describe()
