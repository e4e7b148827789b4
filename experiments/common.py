"""Shared pieces of the experiment scripts: options, the run directory and tables. The CPU-sized
model and training configs are bodiff_jax.configs.recipes, train-or-reuse and evaluation
bodiff_jax.runs (both shared with `bodiff demo`).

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
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from bodiff_jax import runs
from bodiff_jax.evaluation import evaluate as E
from bodiff_jax.io import fileio
from bodiff_jax.runs import machine_info

DEFAULT_RUNS = Path("runs") / "experiments"
DEFAULT_BUDGET_S = 180.0


# ---------------------------------------------------------------------------------------------
# Options


def base_parser(name: str, description: str) -> argparse.ArgumentParser:
    """The options every experiment shares (see the module docstring)."""
    parser = argparse.ArgumentParser(
        prog=f"python -m experiments.{name}", description=description,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default="real", metavar="real|synthetic|DIR",
                        help="the bundled real-motion set (default), the synthetic set or a "
                             "prepared data directory")
    parser.add_argument("--smooth", type=float, default=1.0, metavar="SIGMA",
                        help="the post-processed rows: a Gaussian filter of SIGMA frames "
                             "before the tracker fit, the same for every method (default 1)")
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
    if args.tiny_test and args.data in ("real", "synthetic"):
        return runs.tiny_synthetic_data()
    return E.resolve_data_dir(args.data, progress=not args.quiet)


def evaluate_rows(params, cfg, data: Path, options: E.EvalOptions, *, label: str, args,
                  extractor=None):
    """[raw, post-processed] results of one model (the same post-processing for every method:
    runs.evaluate_raw_and_post with --smooth)."""
    return runs.evaluate_raw_and_post(params, cfg, data, options, label=label,
                                      smooth_sigma=args.smooth, extractor=extractor,
                                      progress=not args.quiet)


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
