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

import numpy as np

from bodiff_jax.inference import batch as batch_inference
from bodiff_jax.training import checkpoint as ckpt_lib
from bodiff_jax.evaluation import evaluate as E
from bodiff_jax import machine
from bodiff_jax.training import train as train_lib
from bodiff_jax.configs import recipes
from bodiff_jax.data.synthetic import motion_set as synthetic
from bodiff_jax.data.prepare import prepare_dataset
from bodiff_jax.data.splits import open_split
from bodiff_jax.evaluation.eval_report import EvalResult
from bodiff_jax.evaluation.metrics import metrics_markdown

__all__ = [
    "DEMO_EVAL_FRAMES",
    "DEMO_FID_STEPS",
    "demo_eval_options",
    "demo_model_options",
    "demo_models",
    "evaluate_model",
    "fid_extractor",
    "fmt",
    "machine_facts",
    "machine_info",
    "published_markdown",
    "say",
    "simple_table",
    "tiny_synthetic_data",
    "train_or_load",
    "training_output",
]

DEMO_EVAL_FRAMES = 240  # `bodiff demo --eval-frames`: every synthetic test clip has as many
DEMO_FID_STEPS = 150  # `bodiff demo --fid-steps`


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


def machine_facts() -> dict[str, Any]:
    """The machine as data: CPU model, whether it has AVX-512, the 1-minute load average and
    `machine_info()`'s line (timings and time budgets belong with the machine)."""
    flags = machine.cpu_flags()
    return {"cpu": machine.cpu_model(), "avx512": any(f.startswith("avx512") for f in flags),
            "bf16": [f for f in machine.BF16_CPU_FLAGS if f in flags],
            "load_1min": round(machine.load_average(), 2), "describe": machine_info()}


# ---------------------------------------------------------------------------------------------
# The demo's models, data and evaluation (shared with experiments/learning_curves.py)


def demo_models(*, tiny_test: bool = False) -> dict[str, tuple[str, Any]]:
    """The two models of `bodiff demo`: key -> (label, model config)."""
    return {"bodiffusion": ("BoDiffusion", recipes.bodiffusion_model(tiny_test=tiny_test)),
            "avatarposer": ("AvatarPoser", recipes.avatarposer_model("single_frame",
                                                                     tiny_test=tiny_test))}


def demo_eval_options(*, steps: int = 50, max_sequences: int | None = None,
                      max_frames: int | None = DEMO_EVAL_FRAMES, fid: bool = True,
                      fid_steps: int = DEMO_FID_STEPS, seed: int = 0,
                      tiny_test: bool = False) -> E.EvalOptions:
    """How `bodiff demo` evaluates: the official sampler, `steps` steps, the first
    `max_frames` frames of each test clip (tiny_test: one 60-frame clip, 2 steps)."""
    return E.EvalOptions(
        steps=2 if tiny_test else steps, sampler="official",
        max_sequences=1 if tiny_test else max_sequences,
        max_frames=60 if tiny_test else (max_frames or None),
        fid=fid, fid_steps=2 if tiny_test else fid_steps,
        fid_max_train_windows=64 if tiny_test else 4000, seed=seed)


def demo_model_options(options: E.EvalOptions, key: str, *, fit_trackers: bool = True,
                       smooth_sigma: float = 0.0) -> E.EvalOptions:
    """`options` for one demo model: for BoDiffusion the Gaussian filter of `smooth_sigma`
    frames and the tracker fit (unless fit_trackers is off); neither for AvatarPoser (the
    paper's protocol for it: no IK)."""
    ours = key == "bodiffusion"
    return dataclasses.replace(options, fit_trackers=fit_trackers and ours,
                               smooth_sigma=smooth_sigma if ours else 0.0)


def post_processing_label(smooth_sigma: float) -> str:
    """How the post-processed rows were made, in words."""
    filt = f"a {smooth_sigma:g}-frame Gaussian filter, then " if smooth_sigma else ""
    return f"{filt}the tracker fit"


class _RawPredictions:
    """The model's raw predictions, each sequence run once (by name), batched like
    make_predictor's (`predict_many`); `post` gives the same predictions post-processed."""

    def __init__(self, model_predict, smooth_sigma: float):
        self.model_predict = model_predict
        self.smooth_sigma = smooth_sigma
        self.cache: dict[str, np.ndarray] = {}

    def _fill(self, seqs, keys) -> list[np.ndarray]:
        todo = [(s, k) for s, k in zip(seqs, keys) if str(s.get("name")) not in self.cache]
        if todo:
            outs = self.model_predict.predict_many([s for s, _ in todo], [k for _, k in todo])
            for (s, _), out in zip(todo, outs):
                self.cache[str(s.get("name"))] = np.asarray(out, np.float32)
        return [self.cache[str(s.get("name"))] for s in seqs]

    def __call__(self, seq, key):
        return self._fill([seq], [key])[0]

    def predict_many(self, seqs, keys):
        return self._fill(seqs, keys)

    @property
    def post(self) -> _PostProcessed:
        return _PostProcessed(self)


class _PostProcessed:
    """`_RawPredictions` after the Gaussian filter and the tracker fit (batched)."""

    def __init__(self, raw: _RawPredictions):
        self.raw = raw

    def predict_many(self, seqs, keys):
        outs = self.raw.predict_many(seqs, keys)
        if self.raw.smooth_sigma:
            outs = batch_inference.smooth_many(outs, self.raw.smooth_sigma)
        return batch_inference.fit_to_trackers_many(
            outs, [np.asarray(s["sparse"], np.float32) for s in seqs])

    def __call__(self, seq, key):
        return self.predict_many([seq], [key])[0]


def evaluate_raw_and_post(params, config, data: Path, options: E.EvalOptions, *, label: str,
                          smooth_sigma: float, extractor=None, split: str = "test",
                          keep_predictions=False, progress: bool = True) -> list[EvalResult]:
    """[raw, post-processed] results of one model on data/split: the model is run once a
    sequence (batched); the second row is the same predictions after the Gaussian filter of
    `smooth_sigma` frames (0 = none) and the tracker fit, the post-processing every method
    gets alike. Rows are named "<label> (raw)" and "<label> (+ <post-processing>)"."""
    raw_options = dataclasses.replace(options, fit_trackers=False, smooth_sigma=0.0)
    raw = _RawPredictions(E.make_predictor(params, config, raw_options), smooth_sigma)
    test = open_split(data, split)
    post_options = dataclasses.replace(options, fit_trackers=True, smooth_sigma=smooth_sigma)
    rows = []
    for name, fn, opts in ((f"{label} (raw)", raw, raw_options),
                           (f"{label} (+ {post_processing_label(smooth_sigma)})", raw.post,
                            post_options)):
        result = E.evaluate_split(fn, test, method=name, options=opts,
                                  fid_extractor=extractor, keep_predictions=keep_predictions,
                                  progress=progress)
        result.info["options"] = opts
        rows.append(result)
    return rows


def tiny_synthetic_data() -> Path:
    """A toy synthetic set (3 train / 2 test sequences of ~2 s) in the cache, prepared: the
    --tiny-test data of the demo and the experiment scripts."""
    root = E.cache_dir() / "synthetic_demo_tiny"
    config = synthetic.SyntheticConfig(min_seconds=1.6, max_seconds=2.0)
    synthetic.ensure_default_set(num_train=3, num_test=2, config=config, root=root,
                                 progress=True)
    out = E.cache_dir() / "prepared" / "synthetic_demo_tiny"
    prepare_dataset(root, "default", out, progress=False)
    return out
