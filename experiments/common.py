"""Shared pieces of the experiment scripts (and of `bodiff demo`): options, CPU-sized model and
training configs, train-or-reuse, evaluation, tables and the run directory.

Every experiment is one command with the same core options:

    python -m experiments.<name> [--data DIR] [--out DIR] [--budget-s S] [--tiny-test]
        [--size cpu|paper] [--max-sequences N] [--max-frames N] [--steps N] [--no-fid]

--data: a prepared directory (`bodiff prepare --out DIR`, e.g. AMASS protocol 1); default the
  bundled synthetic set (generated and prepared on first use, cached).
--out: the run directory (default runs/experiments/<name>): one workdir a trained model, the
  evaluation outputs, table.md and results.json. Models already trained there are reused
  (--retrain trains them again).
--budget-s: training wall time a model (compilation included).
--size: "cpu" (default) = small models that learn something in minutes on a laptop CPU
  (BoDiffusion: DiT 2 x 160 predicting x0, see diffusion_config); "paper" = the published
  sizes (official DiT 21.9 M predicting eps, AvatarPoser 4.1 M, Large 22.4 M), for a GPU.
--tiny-test: a few training steps, one short test clip, two sampling steps: checks that the
  whole experiment runs (the test suite uses it); its numbers mean nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from bodiff_jax import evaluate as E
from bodiff_jax import fileio, machine
from bodiff_jax.eval_report import EvalResult

DEFAULT_RUNS = Path("runs") / "experiments"
DEFAULT_BUDGET_S = 180.0
TINY_TEST_STEPS = 2  # optimizer steps a model in --tiny-test mode


# ---------------------------------------------------------------------------------------------
# Options


def base_parser(name: str, description: str) -> argparse.ArgumentParser:
    """The options every experiment shares (see the module docstring)."""
    parser = argparse.ArgumentParser(
        prog=f"python -m experiments.{name}", description=description,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default=None, metavar="DIR",
                        help="prepared data directory (default: the bundled synthetic set)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help=f"run directory (default: {DEFAULT_RUNS}/{name})")
    parser.add_argument("--budget-s", type=float, default=DEFAULT_BUDGET_S, metavar="S",
                        help="training wall time a model, seconds (default %(default)s)")
    parser.add_argument("--train-steps", type=int, default=None, metavar="N",
                        help="train each model for exactly N steps instead of --budget-s "
                             "seconds (equal steps rather than equal time)")
    parser.add_argument("--size", choices=("cpu", "paper"), default="cpu",
                        help="model sizes: cpu (small, default) or paper (published sizes)")
    parser.add_argument("--tiny-test", action="store_true",
                        help="a few steps on a short clip: checks the pipeline, numbers mean "
                             "nothing")
    parser.add_argument("--max-sequences", type=int, default=None, metavar="N",
                        help="evaluate the first N test sequences (default: all)")
    parser.add_argument("--max-frames", type=int, default=None, metavar="N",
                        help="crop each test sequence to N frames (default: whole)")
    parser.add_argument("--steps", type=int, default=50, metavar="N",
                        help="BoDiffusion sampling steps (default 50, the paper)")
    parser.add_argument("--sampler", choices=("official", "ddim", "ddpm"), default="official",
                        help="BoDiffusion sampler (default official)")
    parser.add_argument("--no-fid", action="store_true", help="skip the FID")
    parser.add_argument("--fid-steps", type=int, default=300, metavar="N",
                        help="FID extractor training steps (cached; default %(default)s)")
    parser.add_argument("--batch-size", type=int, default=None, metavar="B",
                        help="training batch (default 64 cpu / 256 paper)")
    parser.add_argument("--lr", type=float, default=None, help="learning rate (default 1e-3 "
                        "cpu / 1e-4 paper)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--retrain", action="store_true",
                        help="train again even where the run directory holds a model")
    parser.add_argument("--quiet", action="store_true", help="less progress output")
    return parser


def run_dir(args, name: str) -> Path:
    out = Path(args.out) if args.out else DEFAULT_RUNS / name
    out.mkdir(parents=True, exist_ok=True)
    return out


def data_dir(args) -> Path:
    return E.resolve_data_dir(args.data, progress=not args.quiet)


def eval_options(args, **overrides) -> E.EvalOptions:
    """EvalOptions from the shared options (tiny-test: one 60-frame clip, 2 steps)."""
    kw: dict[str, Any] = {"steps": args.steps, "sampler": args.sampler,
                          "max_sequences": args.max_sequences, "max_frames": args.max_frames,
                          "fid": not args.no_fid, "fid_steps": args.fid_steps,
                          "seed": args.seed}
    if args.tiny_test:
        kw.update(steps=min(args.steps, 2), max_sequences=1,
                  max_frames=args.max_frames or 60, fid_steps=min(args.fid_steps, 2),
                  fid_max_train_windows=64)
    kw.update(overrides)
    return E.EvalOptions(**kw)


def say(msg: str, args=None) -> None:
    if args is None or not getattr(args, "quiet", False):
        print(msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# Models and training configs


CPU_DIT_WIDTH = 160


def bodiffusion_model(*, size: str = "cpu", window: int = 41, tiny_test: bool = False):
    """DiT denoiser config: tiny-test 32 x 1, cpu 160 x 2 (4 heads, 855k parameters), paper
    the official 12 x 384.

    The CPU size is not DiTConfig.tiny() (width 64): each frame is one token, so the residual
    stream must carry the frame's 22 x 6 = 132 noise values to predict them; at width 64 the
    eps MSE floors near 1 - 64/132 = 0.52 at every t and sampling never improves (measured).
    Width 160 trains to an MSE of 0.03 in 800 steps.
    """
    from bodiff_jax.models import DiTConfig

    if tiny_test:
        return DiTConfig(width=32, depth=1, heads=2, window=window)
    if size == "paper":
        return dataclasses.replace(DiTConfig.official(), window=window)
    return DiTConfig(width=CPU_DIT_WIDTH, depth=2, heads=4, window=window)


AVATARPOSER_VARIANTS = ("single_frame", "sequence", "large")
AVATARPOSER_LABELS = {"single_frame": "AvatarPoser, single frames",
                      "sequence": "AvatarPoser, predicting sequences",
                      "large": "AvatarPoser-Large"}


def avatarposer_model(variant: str = "single_frame", *, size: str = "cpu", window: int = 41,
                      tiny_test: bool = False):
    """AvatarPoser config of a variant (single_frame | sequence | large) at a size.

    cpu: D 64, 2 layers, FFN 256 (Large: D 128, 4 layers, FFN 512, about 6x the parameters,
    as the paper's Large is about 5.5x its base); paper: the published sizes; tiny-test:
    AvatarPoserConfig.tiny() (Large: 2 layers).
    """
    from bodiff_jax.models.avatarposer import AvatarPoserConfig

    if variant not in AVATARPOSER_VARIANTS:
        raise ValueError(f"AvatarPoser variant must be one of {AVATARPOSER_VARIANTS}, got "
                         f"{variant!r}")
    predict = "sequence" if variant == "sequence" else "last"
    if tiny_test:
        return AvatarPoserConfig.tiny(window=window, predict=predict,
                                      **({"layers": 2} if variant == "large" else {}))
    if size == "paper":
        base = AvatarPoserConfig.large() if variant == "large" else AvatarPoserConfig()
        return dataclasses.replace(base, window=window, predict=predict)
    if variant == "large":
        return AvatarPoserConfig(embed=128, layers=4, heads=8, ffn=512, head_hidden=128,
                                 window=window, predict=predict)
    return AvatarPoserConfig(embed=64, layers=2, heads=4, ffn=256, head_hidden=64,
                             window=window, predict=predict)


def diffusion_config(*, size: str = "cpu", predict: str | None = None):
    """The diffusion process: official (eps prediction) at the paper size; at the CPU size
    the network predicts x0 (`DiffusionConfig(predict="x0")`, as MDM / AGRoL do), which gives
    usable samples after minutes of training where eps prediction needs hours (its x0
    estimate at large t amplifies the eps error by 1 / sqrt(abar) ~ 156)."""
    from bodiff_jax.diffusion.schedule import DiffusionConfig

    return DiffusionConfig(predict=predict or ("eps" if size == "paper" else "x0"))


def experiment_config(model, *, name: str, data_root: str | os.PathLike | None,
                      budget_s: float | None, size: str = "cpu", tiny_test: bool = False,
                      batch_size: int | None = None, lr: float | None = None, seed: int = 0,
                      predict: str | None = None, train_steps: int | None = None):
    """A training config for a short, time-budgeted run.

    cpu: AdamW lr 1e-3, batch 64, 100 warmup steps, constant lr, clip 1, EMA 0.99 (a short
    run: the EMA must forget its initialisation within a few hundred steps); paper size:
    lr 1e-4, batch 256. No periodic evaluation; one checkpoint at the end.
    tiny_test: TINY_TEST_STEPS steps of batch 4. train_steps: exactly that many steps, no
    time budget.
    """
    from bodiff_jax.config import DataConfig, ExperimentConfig, TrainConfig

    window = model.window
    if tiny_test:
        train = TrainConfig(lr=1e-3, lr_scale_by_devices=False, batch_size=batch_size or 4,
                            ema_decay=0.9, num_steps=TINY_TEST_STEPS, log_every=1,
                            eval_every=0, ckpt_every=0, keep_checkpoints=1, val_batches=0,
                            seed=seed, progress_bar=False)
    else:
        paper = size == "paper"
        train = TrainConfig(
            lr=lr or (1e-4 if paper else 1e-3), lr_scale_by_devices=False,
            batch_size=batch_size or (256 if paper else 64), ema_decay=0.99,
            warmup_steps=100, lr_schedule="constant", grad_clip=1.0,
            num_steps=train_steps or 1_000_000, log_every=50, eval_every=0, ckpt_every=0,
            keep_checkpoints=1, val_batches=0, seed=seed,
            time_budget_s=None if train_steps else budget_s)
    return ExperimentConfig(name=name, model=model,
                            diffusion=diffusion_config(size=size, predict=predict),
                            data=DataConfig(root=str(data_root) if data_root else None,
                                            window=window),
                            train=train)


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
    from bodiff_jax import checkpoint as ckpt_lib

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
    from bodiff_jax import train as train_lib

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
    from bodiff_jax.data.splits import open_split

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
    from bodiff_jax.data.splits import open_split

    test = open_split(data, split)
    return E.evaluate_split(E.make_predictor(params, config, options), test, method=method,
                            options=options, fid_extractor=extractor,
                            keep_predictions=keep_predictions, progress=progress)


# ---------------------------------------------------------------------------------------------
# Tables and results


def published_markdown(rows: Mapping[Any, Mapping[str, float]], columns: Sequence[str], *,
                       header: str = "Published") -> str:
    from bodiff_jax.metrics import metrics_markdown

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


def write_table(out: Path, *, title: str, sections: Sequence[str], results: Mapping[str, Any]
                ) -> tuple[Path, Path]:
    """out/table.md (title + sections) and out/results.json, atomically; prints the table."""
    text = f"# {title}\n\n" + "\n\n".join(s.strip("\n") for s in sections) + "\n"
    md = fileio.write_text(out / "table.md", text)
    js = fileio.write_json(out / "results.json", {"title": title, **results})
    print(text, flush=True)
    print(f"wrote {md} and {js}", flush=True)
    return md, js


def describe_run(args, data: Path) -> dict[str, Any]:
    return {"data": str(data), "size": args.size, "budget_s": args.budget_s,
            "tiny_test": bool(args.tiny_test), "seed": args.seed,
            "machine": machine_info(), "argv": sys.argv[1:],
            "time": time.strftime("%Y-%m-%d %H:%M:%S")}


def timed(fn: Callable[[], Any], repeats: int) -> tuple[float, float, list[float]]:
    """(min, median, all) wall seconds of `repeats` calls of fn (each blocked until ready)."""
    import statistics

    import jax

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return min(times), statistics.median(times), times
