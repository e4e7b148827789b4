"""Learning curves: the demo's two models after 1, 2.5, 5, 10 and 20 minutes of training.

    python -m experiments.learning_curves                        # about an hour, idle 2 cores
    python -m experiments.learning_curves --marks 30 60 120      # quicker
    python -m experiments.learning_curves --evaluate-only        # evaluate the snapshots again
    python -m experiments.learning_curves --models bodiffusion   # one model

Trains each of `bodiff demo`'s two models (BoDiffusion, DiT 2 x 160 predicting x0;
AvatarPoser, single frames) ONCE on the bundled real-motion set (--data synthetic: the
synthetic set), with a time budget of the last
mark (default 1200 s) and the learning-rate schedule laid over that whole budget as usual;
the trainer saves a snapshot of the state when its training clock first passes each mark
(`train.snapshot_at_s`; the clock stops while snapshots are written). Each snapshot is then
evaluated as `bodiff demo` evaluates its final models: the test split (the first 40 clips,
their first 240 frames), BoDiffusion with the official 50-step sampler, every model twice
under the same conditions: raw, and with the same post-processing for both (the demo's
Gaussian filter, --smooth, then the tracker fit); no FID: MPJPE, MPJRE, H-PE, L-PE, jitter (and
the ground truth's).
A snapshot at the last mark taken when the budget's schedule ended (about 2% before the
budget, see train) is the final model; its training seconds are stated.

So every snapshot of one model comes from a single run: the one at 5 min is the state after
5 min of a 20-minute schedule (the learning rate still high), not a model trained for
5 minutes, which `bodiff demo --budget-s 300` gives.

Outputs in --out (default runs/learning_curves): results.json, table.md (one row per model x
mark), learning_curves.png (MPJPE, H-PE, L-PE and jitter against training minutes, log x),
and a training workdir a model (bodiffusion/, avatarposer/: checkpoints, snapshots/<mark>s/,
metrics.jsonl). A model whose every snapshot is present is not trained again (a run stopped
midway trains the unfinished model from the start). It prints the table, the first mark at
which BoDiffusion's MPJPE is below AvatarPoser's ("curves cross"), and the machine (CPU,
AVX-512 or not, load) at the start and the end; the time budgets mean little without it.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from bodiff_jax.evaluation import evaluate as E
from bodiff_jax.io import fileio
from bodiff_jax import machine, runs
from bodiff_jax.training import train_clock
from bodiff_jax.training import train as train_lib
from bodiff_jax.configs import recipes
from bodiff_jax.errors import UserError
from bodiff_jax.inference.smoothing import DEFAULT_SIGMA as DEFAULT_SMOOTH_SIGMA

NAME = "learning_curves"
DEFAULT_MARKS = (60.0, 150.0, 300.0, 600.0, 1200.0)
DEFAULT_OUT = Path("runs") / NAME
MODEL_KEYS = ("bodiffusion", "avatarposer")
# (results key, table header, panel title) of the curves
CURVES = (("mpjpe_cm", "MPJPE [cm]", "MPJPE [cm]"), ("hand_pe_cm", "H-PE [cm]", "H-PE [cm]"),
          ("lower_pe_cm", "L-PE [cm]", "L-PE [cm]"),
          ("jitter_km_s3", "Jitter [km/s^3]", "Jitter [km/s^3]"))
TABLE_METRICS = ("mpjpe_cm", "mpjre_deg", "hand_pe_cm", "lower_pe_cm", "jitter_km_s3",
                 "gt_jitter_km_s3")
HEADERS = {"mpjpe_cm": "MPJPE [cm]", "mpjre_deg": "MPJRE [deg]", "hand_pe_cm": "H-PE [cm]",
           "lower_pe_cm": "L-PE [cm]", "jitter_km_s3": "Jitter [km/s^3]",
           "gt_jitter_km_s3": "GT jitter [km/s^3]"}


def build_parser() -> argparse.ArgumentParser:
    first, _, rest = __doc__.partition("\n\n")
    p = argparse.ArgumentParser(prog=f"python -m experiments.{NAME}", description=first,
                                epilog=rest, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--marks", type=float, nargs="+", default=list(DEFAULT_MARKS), metavar="S",
                   help="training seconds of the snapshots, increasing; the last is the time "
                        "budget (default %(default)s)")
    p.add_argument("--models", nargs="+", choices=MODEL_KEYS, default=list(MODEL_KEYS),
                   help="which models (default: both)")
    p.add_argument("--out", default=str(DEFAULT_OUT), metavar="DIR",
                   help="run directory (default %(default)s)")
    p.add_argument("--data", default="real", metavar="real|synthetic|DIR",
                   help="the bundled real-motion set (default), the synthetic set or a "
                        "prepared data directory")
    p.add_argument("--evaluate-only", action="store_true",
                   help="evaluate the snapshots already in --out again; train nothing")
    p.add_argument("--eval-frames", type=int, default=runs.DEMO_EVAL_FRAMES, metavar="N",
                   help="crop each test clip to N frames (0: whole clips; default %(default)s)")
    p.add_argument("--eval-sequences", type=int, default=40, metavar="N",
                   help="evaluate the first N test clips (0: all; default %(default)s)")
    p.add_argument("--steps", type=int, default=50, help="BoDiffusion sampling steps")
    p.add_argument("--smooth", type=float, default=DEFAULT_SMOOTH_SIGMA, metavar="SIGMA",
                   help="the post-processed rows: the demo's Gaussian filter over frames "
                        "before the tracker fit (0 = off; default %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tiny-test", action="store_true",
                   help="toy models and data: checks the pipeline (the test suite); numbers "
                        "mean nothing")
    p.add_argument("--quiet", action="store_true", help="less progress output")
    return p


def _experiment_config(key: str, model, marks: tuple[float, ...], data: Path, args):
    """The demo's recipe, budget = the last mark, snapshots at the marks."""
    cfg = recipes.experiment_config(model, name=f"{NAME}_{key}", data_root=str(data),
                                   budget_s=marks[-1], tiny_test=args.tiny_test, seed=args.seed)
    train = dataclasses.replace(cfg.train, snapshot_at_s=marks, time_budget_s=marks[-1],
                                num_steps=max(cfg.train.num_steps, 1_000_000))
    return dataclasses.replace(cfg, train=train)


def _snapshot_dir(workdir: Path, mark: float) -> Path:
    return workdir / train_clock.SNAPSHOTS_DIR / train_clock.snapshot_name(mark)


def _finished(workdir: Path, marks) -> bool:
    return all(train_clock.read_snapshot(_snapshot_dir(workdir, m)) is not None for m in marks)


def _train(key: str, label: str, cfg, workdir: Path, args) -> dict[str, Any] | None:
    """Trains one model with snapshots at the marks unless all of them are there already.
    Returns train_or_load's info (None when the snapshots were reused)."""
    marks = cfg.train.snapshot_at_s
    if _finished(workdir, marks):
        runs.say(f"[train] {label}: every snapshot is in {workdir / 'snapshots'}: not trained "
                 "again", args)
        return None
    for old in (workdir / train_clock.SNAPSHOTS_DIR,):  # a run stopped midway: start again
        if old.exists():
            shutil.rmtree(old)
    _, _, info = runs.train_or_load(cfg, workdir, retrain=True, label=label,
                                    progress=not args.quiet)
    if not _finished(workdir, marks):
        raise RuntimeError(f"{workdir}: training ended without every snapshot")
    return info


def _evaluate(key: str, label: str, workdir: Path, marks, data: Path, options, args
              ) -> list[dict[str, Any]]:
    rows = []
    for mark in marks:
        path = _snapshot_dir(workdir, mark)
        meta = train_clock.read_snapshot(path)
        if meta is None:
            runs.say(f"[eval] {label}: no snapshot at {mark:g} s ({path}): skipped", args)
            continue
        params, cfg, _ = E.load_model(path)
        t0 = time.monotonic()
        raw, post = runs.evaluate_raw_and_post(params, cfg, data, options, label=label,
                                               smooth_sigma=args.smooth,
                                               progress=not args.quiet)
        row = {"mark_s": mark, "train_s": meta["train_s"], "step": meta["step"],
               "lr": meta["lr"], "reached": meta["reached"], "eval_s":
               round(time.monotonic() - t0, 1), **{k: raw.overall[k] for k in TABLE_METRICS},
               **{f"post_{k}": post.overall[k] for k in TABLE_METRICS}}
        rows.append(row)
        runs.say(f"[eval] {label} at {mark:g} s (step {row['step']}): MPJPE raw "
                 f"{row['mpjpe_cm']:.2f} / post {row['post_mpjpe_cm']:.2f} cm, jitter raw "
                 f"{row['jitter_km_s3']:.2f} km/s^3 ({row['eval_s']:.0f} s)", args)
    return rows


def curves_cross(models: dict[str, dict], key: str = "mpjpe_cm") -> float | None:
    """The first mark at which BoDiffusion's `key` (raw MPJPE; "post_mpjpe_cm": both
    post-processed) is below AvatarPoser's (None: at none of the marks both were evaluated
    at)."""
    if not {"bodiffusion", "avatarposer"} <= set(models):
        return None
    ap = {r["mark_s"]: r[key] for r in models["avatarposer"]["snapshots"]}
    for row in models["bodiffusion"]["snapshots"]:
        if row["mark_s"] in ap and row[key] < ap[row["mark_s"]]:
            return row["mark_s"]
    return None


def _table(models: dict[str, dict]) -> str:
    headers = ["Model", "rows", "mark [s]", "trained [s]", "step"] + [
        HEADERS[k] for k in TABLE_METRICS]
    rows = []
    for entry in models.values():
        for kind, prefix in (("raw", ""), ("post-processed", "post_")):
            for r in entry["snapshots"]:
                rows.append([entry["label"], kind, f"{r['mark_s']:g}",
                             f"{r['train_s']:.0f}" + ("" if r["reached"] else " (end)"),
                             runs.fmt(int(r["step"]))]
                            + [runs.fmt(r[prefix + k]) for k in TABLE_METRICS])
    return runs.simple_table(headers, rows)


def plot_curves(models: dict[str, dict], path: Path, *, marks, title: str) -> Path:
    """learning_curves.png: one panel a metric of CURVES against training minutes (log x,
    ticked at the marks)."""
    from bodiff_jax.io.viz import require_matplotlib

    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import NullFormatter

    fig = Figure(figsize=(10, 7.5), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2).ravel()
    for ax, (key, _, panel) in zip(axes, CURVES):
        for entry in models.values():
            rows = entry["snapshots"]
            if rows:
                line, = ax.plot([r["train_s"] / 60.0 for r in rows], [r[key] for r in rows],
                                "o-", label=f"{entry['label']} raw")
                ax.plot([r["train_s"] / 60.0 for r in rows], [r["post_" + key] for r in rows],
                        "s--", color=line.get_color(), alpha=0.7,
                        label=f"{entry['label']} post-processed")
        if key == "jitter_km_s3":
            gt = [r["gt_jitter_km_s3"] for e in models.values() for r in e["snapshots"]]
            if gt:
                ax.axhline(gt[0], color="gray", linestyle="--", label="ground truth")
        ax.set_xscale("log")
        ax.set_xticks([m / 60.0 for m in marks], [f"{m / 60.0:.3g}" for m in marks])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_title(panel)
        ax.set_xlabel("training [min]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return fileio.atomic_write(path, lambda f: fig.savefig(f, format="png"))


def _check_marks(marks: list[float]) -> tuple[float, ...]:
    marks_t = tuple(float(m) for m in marks)
    try:
        train_lib.TrainConfig(snapshot_at_s=marks_t, time_budget_s=marks_t[-1])
    except ValueError as err:
        raise UserError(f"--marks: {err}") from None
    return marks_t


def main(argv: list[str] | None = None) -> int:
    machine.retain_freed_memory()  # as `bodiff` does, before JAX starts its threads
    args = build_parser().parse_args(argv)
    try:
        return _main(args, sys.argv[1:] if argv is None else list(argv))
    except UserError as err:
        print(f"python -m experiments.{NAME}: error: {err}", file=sys.stderr)
        return 2


def _main(args, argv: list[str]) -> int:
    marks = _check_marks(args.marks)
    if not 0 <= args.smooth < float("inf"):
        raise UserError(f"--smooth must be a number of frames >= 0, got {args.smooth}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = runs.machine_facts()
    print(f"[machine at start] {start['cpu']}, AVX-512 {'yes' if start['avx512'] else 'no'}, "
          f"load {start['load_1min']:.2f}; {start['describe']}", flush=True)
    if args.tiny_test and args.data in ("real", "synthetic"):
        data = runs.tiny_synthetic_data()
    else:
        data = E.resolve_data_dir(args.data, progress=not args.quiet)
    options = runs.demo_eval_options(steps=args.steps,
                                     max_sequences=args.eval_sequences or None,
                                     max_frames=args.eval_frames, fid=False, seed=args.seed,
                                     tiny_test=args.tiny_test)
    specs = runs.demo_models(tiny_test=args.tiny_test)
    t0 = time.monotonic()
    trained: dict[str, Any] = {}
    if not args.evaluate_only:
        for key in args.models:
            label, model = specs[key]
            cfg = _experiment_config(key, model, marks, data, args)
            trained[key] = _train(key, label, cfg, out / key, args)
    models: dict[str, dict] = {}
    results: dict[str, Any] = {"title": "Learning curves", "marks_s": list(marks),
                               "data": str(data), "options": options,
                               "tiny_test": bool(args.tiny_test), "machine_start": start,
                               "argv": argv,
                               "models": models}
    for key in args.models:
        label = specs[key][0]
        rows = _evaluate(key, label, out / key, marks, data, options, args)
        models[key] = {"label": label, "workdir": str(out / key), "train": trained.get(key),
                       "eval_options": options, "smooth_sigma": args.smooth,
                       "snapshots": rows}
        fileio.write_json(out / "results.json", results)  # so far (a long run)
    if not any(m["snapshots"] for m in models.values()):
        raise UserError(f"{out}: no snapshot to evaluate (train first: without "
                        "--evaluate-only)")
    cross = curves_cross(models)
    cross_post = curves_cross(models, "post_mpjpe_cm")
    end = runs.machine_facts()
    results.update(curves_cross_mark_s=cross, curves_cross_post_mark_s=cross_post,
                   machine_end=end,
                   seconds=round(time.monotonic() - t0, 1))
    crop = (f"the first {options.max_frames} frames of each clip" if options.max_frames
            else "whole clips")
    note = (f"Data `{data}`, test split, {crop}; BoDiffusion: official sampler, "
            f"{options.steps} steps; every model raw and with the same post-processing "
            f"({runs.post_processing_label(args.smooth)}). Each model trained once "
            f"with a {marks[-1]:g} s budget (the lr schedule over all of it), snapshots at the "
            f"marks; \"(end)\": the run ended (its schedule done) before the mark. Machine at "
            f"start: {start['describe']}; AVX-512 {'yes' if start['avx512'] else 'no'}; at "
            f"the end load {end['load_1min']:.2f}."
            + (" TINY TEST: the numbers mean nothing." if args.tiny_test else ""))
    def says(mark, what):
        return (f"curves cross ({what}): BoDiffusion's MPJPE is below AvatarPoser's from the "
                f"{mark:g} s mark" if mark is not None else
                f"curves cross ({what}): not at any mark")

    cross_line = says(cross, "raw") + ".\n" + says(cross_post, "same post-processing")
    text = (f"# Learning curves: BoDiffusion vs AvatarPoser\n\n{note}\n\n{_table(models)}\n"
            f"{cross_line}.\n")
    fileio.write_text(out / "table.md", text)
    plot = plot_curves(models, out / "learning_curves.png", marks=marks,
                       title=f"Learning curves, {args.data} test split"
                       if args.data in ("real", "synthetic") else "Learning curves")
    fileio.write_json(out / "results.json", results)
    print()
    print(text, flush=True)  # the table and, last, the "curves cross" line
    print(f"[machine at end] {end['cpu']}, AVX-512 {'yes' if end['avx512'] else 'no'}, "
          f"load {end['load_1min']:.2f}", flush=True)
    print(f"wrote {out / 'table.md'}, {out / 'results.json'} and {plot}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
