"""`bodiff demo`: the whole project in a few minutes on a CPU, from nothing.

    bodiff demo                       # ~8 min on an idle 2-core CPU (budget 150 s a model)
    bodiff demo --budget-s 60         # quicker, worse models
    bodiff demo --data synthetic      # the bundled synthetic motion set instead
    bodiff demo --out runs/demo2 --data DATA   # a prepared AMASS (or BVH) directory instead

Steps (progress and elapsed time shown throughout):
1. prepares the bundled real-motion set (Bandai Namco Research motion capture retargeted onto
   SMPL, bodiff_jax/data/bandai.py; first run only: cached in $BODIFF_CACHE or
   ~/.cache/bodiff_jax);
2. trains a small BoDiffusion (DiT 2 x 160, 855k parameters) for --budget-s seconds; at this
   size the network predicts x0 instead of the official eps (DiffusionConfig(predict="x0"):
   usable samples after minutes instead of hours; see bodiff_jax/configs/recipes.py);
3. trains a small AvatarPoser (single frames, D 64, 2 layers, 120k parameters) as long;
4. evaluates both on the test split (the first --eval-sequences sequences, default 40, each
   cropped to its first --eval-frames frames, default 240 = 4 s), BoDiffusion with the
   official 50-step sampler; every method twice: its raw output, and the same post-processing
   for both (a --smooth-frame Gaussian filter, then the tracker fit: wrists on the tracked
   controllers, head and wrists at the tracked orientations); FID with the project's
   extractor (trained once, cached); with the real set also the held-out style (elderly
   people, never trained on), raw;
5. prints the Table-1-style comparison (with the published numbers for reference), writes an
   animated GIF of one test sequence (ground truth, BoDiffusion, AvatarPoser side by side,
   tracked head and wrists marked), a still of it, and a per-joint error plot, and says where
   the files are.

Outputs in --out (default runs/demo): table.md, results.json, metrics.json / metrics.md (per
sequence), demo.gif, demo_frame.png, per_joint_error.png, and a training workdir a model
(bodiffusion/, avatarposer/: checkpoints, metrics.jsonl, TensorBoard events). A rerun trains
again (fresh) unless --reuse. --tiny-test runs every step at a toy size in well under a minute
of compute (for the test suite; its numbers mean nothing).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

DEFAULT_BUDGET_S = 150.0
DEFAULT_EVAL_FRAMES = 240
DEFAULT_EVAL_SEQUENCES = 40
HELDOUT_EVAL_SEQUENCES = 20
DEFAULT_FID_STEPS = 150
_DEMO_NAMES = {"bodiffusion": "demo_bodiffusion", "avatarposer": "demo_avatarposer"}


def build_parser() -> argparse.ArgumentParser:
    from bodiff_jax.commands import _common as C

    first, examples, notes = C.split_doc(__doc__)
    p = C.make_parser("bodiff demo", first, examples, notes=notes)
    p.add_argument("--budget-s", type=float, default=DEFAULT_BUDGET_S, metavar="S",
                   help="training wall time a model, seconds (default %(default)s)")
    p.add_argument("--out", default="runs/demo", metavar="DIR",
                   help="output directory (default %(default)s)")
    p.add_argument("--data", default="real", metavar="real|synthetic|DIR",
                   help="the bundled real-motion set (default), the bundled synthetic set, "
                        "or a prepared data directory (`bodiff prepare --out`)")
    p.add_argument("--eval-frames", type=int, default=DEFAULT_EVAL_FRAMES, metavar="N",
                   help="crop each test sequence to N frames (0: whole sequences; default "
                        "%(default)s)")
    p.add_argument("--eval-sequences", type=int, default=DEFAULT_EVAL_SEQUENCES, metavar="N",
                   help="evaluate the first N test sequences (0: all; default %(default)s)")
    p.add_argument("--steps", type=int, default=50, help="BoDiffusion sampling steps")
    p.add_argument("--smooth", type=float, default=C.DEFAULT_SMOOTH_SIGMA, metavar="SIGMA",
                   help="the post-processed rows: a Gaussian filter over frames of width SIGMA "
                        "frames before the tracker fit (0 = off; default %(default)s)")
    p.add_argument("--fid-steps", type=int, default=DEFAULT_FID_STEPS, metavar="N",
                   help="FID extractor training steps (cached; default %(default)s)")
    p.add_argument("--no-fid", action="store_true", help="skip the FID")
    p.add_argument("--no-gif", action="store_true", help="skip the GIF and the plots")
    p.add_argument("--gif-frames", type=int, default=120, metavar="N",
                   help="GIF length in frames at 25 fps (default %(default)s)")
    p.add_argument("--reuse", action="store_true",
                   help="reuse models trained by an earlier demo in --out")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of training and sampling (default %(default)s)")
    p.add_argument("--quiet", action="store_true",
                   help="no progress messages: the results table and the files written only")
    p.add_argument("--tiny-test", action="store_true",
                   help="toy sizes everywhere (the test suite's end-to-end check)")
    return p


class _Clock:
    def __init__(self, quiet: bool = False):
        self.t0 = time.monotonic()
        self.quiet = quiet

    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def log(self, msg: str) -> None:
        if not self.quiet:
            print(f"[demo {self.elapsed():6.1f} s] {msg}", flush=True)


def _check_workdir(workdir: Path, expected_name: str) -> None:
    """Refuse to retrain over a training run the demo did not make."""
    cfg = workdir / "config.json"
    if cfg.is_file():
        try:
            name = json.loads(cfg.read_text()).get("name")
        except ValueError:
            name = None
        if name != expected_name:
            raise ValueError(f"{workdir} holds a training run named {name!r}, not the demo's; "
                             "choose another --out")


def main(argv: list[str] | None = None) -> int:
    """`bodiff demo`: exit status 0, or 2 with one line on stderr for a user error."""
    from bodiff_jax.commands import _common

    return _common.run_command("bodiff demo", _main, argv)


def _main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from bodiff_jax.commands import _common as C
    from bodiff_jax.errors import UserError

    if args.budget_s <= 0:
        raise UserError(f"--budget-s must be > 0, got {args.budget_s}")
    if not 0 <= args.smooth < float("inf"):
        raise UserError(f"--smooth must be a number of frames >= 0, got {args.smooth}")
    if args.data not in ("real", "synthetic") and not Path(args.data).expanduser().is_dir():
        raise UserError(f"--data {args.data}: no such directory (expected real, synthetic or "
                        "the --out of `bodiff prepare`)")
    if args.eval_sequences is not None and args.eval_sequences < 0:
        raise UserError(f"--eval-sequences must be >= 0, got {args.eval_sequences}")
    C.check_writable_dir(args.out, "--out")
    if not args.no_gif:
        from bodiff_jax.io.viz import require_matplotlib

        try:
            require_matplotlib()
        except UserError as err:
            raise UserError(f"{err} (or bodiff demo --no-gif)") from None
    clock = _Clock(args.quiet)
    clock.log("starting: JAX and the project load (a few seconds)")
    import jax

    from bodiff_jax.evaluation import evaluate as E
    from bodiff_jax.io import fileio
    from bodiff_jax import models, runs
    from bodiff_jax.evaluation import metrics as metrics_lib
    from bodiff_jax.configs import recipes
    from bodiff_jax.data.splits import open_split
    from bodiff_jax.evaluation.eval_report import write_results
    from bodiff_jax.evaluation.published import PUBLISHED_NOTE, PUBLISHED_TABLE1

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tiny = args.tiny_test
    clock.log(f"JAX {jax.__version__} on {jax.devices()[0].platform}; outputs in {out}")

    # 1. data -------------------------------------------------------------------------------
    if args.data == "real" and not tiny:
        clock.log("step 1/5: the bundled real-motion set (Bandai Namco Research, retargeted "
                  "onto SMPL; prepared on first use, then cached)")
        data = E.resolve_data_dir("real")
    elif args.data in ("real", "synthetic"):
        clock.log("step 1/5: the synthetic motion set (generated and prepared on first use, "
                  "then cached)")
        data = runs.tiny_synthetic_data() if tiny else E.resolve_data_dir(None)
    else:
        data = E.resolve_data_dir(args.data)
        clock.log(f"step 1/5: data: {data}")
    test = open_split(data, "test")
    clock.log(f"data ready: {data} ({len(open_split(data, 'train'))} train / {len(test)} "
              f"test sequences)")

    # 2-3. training -------------------------------------------------------------------------
    trained = {}
    specs = [(key, label, model)
             for key, (label, model) in runs.demo_models(tiny_test=tiny).items()]
    for i, (key, label, model) in enumerate(specs):
        workdir = out / key
        _check_workdir(workdir, _DEMO_NAMES[key])
        cfg = recipes.experiment_config(model, name=_DEMO_NAMES[key], data_root=str(data),
                                       budget_s=args.budget_s, tiny_test=tiny,
                                       seed=args.seed)
        if tiny:  # the tiny set lives in the cache, not at the default synthetic root
            cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, root=str(data)))
        n_params = models.count_params(jax.eval_shape(
            lambda k, m=model: models.init_params(k, m), jax.random.key(0)))
        clock.log(f"step {2 + i}/5: training {label} ({type(model).__name__}, {n_params:,} "
                  f"parameters) for up to {args.budget_s:.0f} s "
                  + ("" if tiny else "(the bar counts toward the steps the budget fits, "
                     "estimated after the first steps)"))
        params, cfg, info = runs.train_or_load(cfg, workdir, retrain=not args.reuse,
                                                 label=label, progress=not args.quiet)
        info["params"] = n_params
        trained[key] = (label, params, cfg, info)
        clock.log(f"{label}: {info['steps']} steps" + (
            f" in {info['seconds']:.0f} s" if info.get("seconds") else " (reused)"))

    # 4. evaluation -------------------------------------------------------------------------
    options = runs.demo_eval_options(steps=args.steps, max_sequences=args.eval_sequences or None,
                                     max_frames=args.eval_frames, fid=not args.no_fid,
                                     fid_steps=args.fid_steps, seed=args.seed, tiny_test=tiny)
    count = len(test) if options.max_sequences is None else min(len(test),
                                                                options.max_sequences)
    crop = f", first {options.max_frames} frames each" if options.max_frames else ""
    post = runs.post_processing_label(args.smooth)
    clock.log(f"step 4/5: evaluating both on the test split ({count} sequences{crop}), raw and "
              f"with the same post-processing ({post})")
    extractor = runs.fid_extractor(data, options)
    gif_name = test.names[0]
    heldout = "heldout" if (data / "heldout" / "meta.json").is_file() else None
    results, held_results = [], []
    method_options = {}  # what each row was evaluated with (results.json records it)
    for key in ("bodiffusion", "avatarposer"):
        label, params, cfg, _ = trained[key]
        t0 = time.monotonic()
        rows = runs.evaluate_raw_and_post(params, cfg, data, options, label=label,
                                          smooth_sigma=args.smooth, extractor=extractor,
                                          keep_predictions=True)
        results.extend(rows)
        for r in rows:
            method_options[r.method] = r.info.get("options")
        clock.log(f"{label}: MPJPE raw {rows[0].overall['mpjpe_cm']:.2f} cm / post-processed "
                  f"{rows[1].overall['mpjpe_cm']:.2f} cm, jitter raw "
                  f"{rows[0].overall['jitter_km_s3']:.2f} km/s^3 "
                  f"({time.monotonic() - t0:.0f} s)")
        if heldout and not tiny:
            held_opts = dataclasses.replace(options, max_sequences=HELDOUT_EVAL_SEQUENCES,
                                            fid=False)
            held_results.append(runs.evaluate_model(
                params, cfg, data, held_opts, method=f"{label} (raw)", split=heldout))
    # raw rows first, then the post-processed ones
    results = [r for r in results if r.method.endswith("(raw)")] + \
        [r for r in results if not r.method.endswith("(raw)")]
    trained_for = (f"{recipes.TINY_TEST_STEPS} steps" if tiny
                   else f"up to {args.budget_s:.0f} s")
    note = (f"Data `{data}`, test split, {count} sequence(s){crop}; BoDiffusion: official "
            f"sampler, {options.steps} steps; every method raw and with the same "
            f"post-processing ({post}); models trained {trained_for} each "
            f"(`bodiff demo`, {jax.devices()[0].platform}).")
    notes = [note]
    json_path, md_path = write_results(out, results, title="bodiff demo", notes=notes,
                                       meta={"data": str(data), "options": options,
                                             "budget_s": args.budget_s})

    # 5. pictures ---------------------------------------------------------------------------
    files = {"table": out / "table.md", "results": out / "results.json",
             "metrics": md_path, "metrics_json": json_path}
    if not args.no_gif:
        clock.log("step 5/5: the GIF of one test sequence and the per-joint error plot")
        try:
            files.update(_pictures(out, test, results, gif_name, options, args, tiny))
        except Exception as err:  # noqa: BLE001  pictures are a bonus: keep the table
            clock.log(f"warning: could not draw the pictures ({type(err).__name__}: {err})")
    else:
        clock.log("step 5/5: pictures skipped (--no-gif)")

    # the table ------------------------------------------------------------------------------
    gt_jitter = results[0].overall["gt_jitter_km_s3"]
    training = runs.simple_table(
        ["Method", "parameters", "train steps", "train s", "final loss"],
        [[label, f"{info['params']:,}", info["steps"], info.get("seconds") or "-",
          runs.fmt(info.get("final_loss"), 4)]
         for label, _, _, info in trained.values()])
    columns = (*metrics_lib.TABLE1_COLUMNS, "hand_pe_cm", "lower_pe_cm")
    ours = metrics_lib.metrics_markdown({r.method: r.overall for r in results}, columns)
    held = (metrics_lib.metrics_markdown({r.method: r.overall for r in held_results},
                                         [c for c in columns if c != "fid"])
            if held_results else "")
    sections = [
        (notes[0] + f" Ground-truth jitter of these clips: {gt_jitter:.2f} km/s^3."
         + (" TINY TEST: the numbers mean nothing." if tiny else "") + "\n"),
        "## Ours (bodiff demo)\n", ours,
        *((f"## Held-out style (elderly, never trained on; {HELDOUT_EVAL_SEQUENCES} "
           "sequences, raw)\n", held) if held else ()),
        "## Training\n", training,
        "## Published (seed Table 1, AMASS protocol 1, days of GPU training)\n",
        runs.published_markdown(PUBLISHED_TABLE1, metrics_lib.TABLE1_COLUMNS),
        PUBLISHED_NOTE + "\n",
    ]
    text = "# bodiff demo: BoDiffusion vs AvatarPoser\n\n" + "\n\n".join(
        s.strip("\n") for s in sections) + "\n"
    fileio.write_text(files["table"], text)
    fileio.write_json(files["results"], {
        "data": str(data), "options": options, "budget_s": args.budget_s,
        "methods": {r.method: {"overall": r.overall,
                               "train": trained[_key_of(r.method)][3],
                               "options": method_options[r.method]} for r in results},
        "heldout": {r.method: r.overall for r in held_results},
        "published": PUBLISHED_TABLE1, "gif_sequence": gif_name,
        "seconds": round(clock.elapsed(), 1), "machine": runs.machine_info()})
    print()
    print(text, flush=True)
    clock.log(f"done in {clock.elapsed():.0f} s. Files:")
    for what, path in files.items():
        print(f"  {what:<14} {path}")
    print(f"  {'workdirs':<14} {out / 'bodiffusion'}, {out / 'avatarposer'} (checkpoints: "
          f"`bodiff evaluate --checkpoint {out / 'bodiffusion'}`, "
          f"`bodiff sample --checkpoint {out / 'bodiffusion'} --input FILE`)", flush=True)
    return 0


def _key_of(method: str) -> str:
    return "bodiffusion" if method.startswith("BoDiffusion") else "avatarposer"


def _pictures(out: Path, test, results, name: str, options, args, tiny: bool) -> dict:
    import numpy as np

    from bodiff_jax.evaluation import metrics as metrics_lib
    from bodiff_jax.io import viz

    seq = test.sequence(0)
    stop = options.max_frames or len(seq["positions"])
    gt = np.asarray(seq["positions"][:stop])
    panels = [gt] + [r.predictions[name]["positions"] for r in results]
    labels = ["Ground truth"] + [r.method.split(" (+")[0] + " + post" if " (+" in r.method
                                 else r.method for r in results]
    gif = viz.animate_skeletons(panels, labels, out / "demo.gif", fps=viz.DEFAULT_FPS,
                                max_frames=5 if tiny else args.gif_frames,
                                dpi=50 if tiny else 70,
                                title=f"test sequence {name} (markers: tracked head and hands)")
    frame = viz.save_frame_png(panels, labels, out / "demo_frame.png",
                               frame=min(len(gt) - 1, 60), dpi=60 if tiny else 100,
                               title=f"test sequence {name}")
    index = {n: i for i, n in enumerate(test.names)}
    errors = {}
    for r in results:  # mean over the evaluated sequences of each one's per-joint error
        per = [metrics_lib.per_joint_position_error_cm(
            p["positions"], test.sequence(index[n])["positions"][: len(p["positions"])])
            for n, p in r.predictions.items()]
        errors[r.method] = np.mean(per, axis=0)
    plot = viz.plot_per_joint_error(errors, out / "per_joint_error.png",
                                    title=f"Per-joint position error, {args.data} test split"
                                    if args.data in ("real", "synthetic")
                                    else "Per-joint position error")
    return {"gif": Path(gif), "gif_frame": Path(frame), "per_joint_plot": Path(plot)}


if __name__ == "__main__":
    sys.exit(main())
