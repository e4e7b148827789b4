"""Quality against the number of sampling steps (5 ... 1000) and the sampler kind.

    python -m experiments.ddim_steps                              # synthetic set, CPU size
    python -m experiments.ddim_steps --checkpoint runs/official --data DATA --max-sequences 0
    python -m experiments.ddim_steps --step-list 5,10,50 --samplers ddim

Trains one BoDiffusion (W = 41; or reuses the run directory's, or --checkpoint DIR), then
samples the test split with every combination of --step-list (default 5, 10, 25, 50, 100,
1000 respaced steps) and --samplers (default official, ddim, ddpm):

- official: the released test script's "ddimN" run (floor(999 N / 1000) ancestral
  posterior-mean steps, no noise; docs/REFERENCE.md section 9),
- ddim: true DDIM with eta = 0 (deterministic),
- ddpm: ancestral sampling with the respaced posterior variance (stochastic).

Every row uses the same sequences and seed. By default only the first 10 test sequences are
sampled (1000 steps x 3 samplers is the slow part: about 10 min on a 2-core CPU at the CPU
size); --max-sequences 0 samples them all. Prints Jitter, MPJVE, MPJPE, MPJRE, FID and the
sampling seconds a row; writes table.md and results.json to the run directory (default
runs/experiments/ddim_steps). Expected: quality saturates after a few tens of steps (the paper
uses 50); ddpm is noisier (higher jitter) at few steps.
"""

from __future__ import annotations

import sys
import time

from bodiff_jax.evaluation import evaluate as E
from bodiff_jax import machine, models, runs
from bodiff_jax.configs import recipes
from bodiff_jax.evaluation.metrics import TABLE1_COLUMNS, metrics_markdown
from experiments import common

NAME = "ddim_steps"
STEP_LIST = (5, 10, 25, 50, 100, 1000)
SAMPLERS = ("official", "ddim", "ddpm")
DEFAULT_MAX_SEQUENCES = 10


def _ints(text: str, what: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values or min(values) < 1:
        raise ValueError(f"{what} {text!r}: expected a comma list of positive integers")
    return values


def main(argv: list[str] | None = None) -> int:
    machine.retain_freed_memory()  # as `bodiff` does, before JAX starts its threads
    parser = common.base_parser(NAME, __doc__)
    parser.add_argument("--step-list", default=",".join(map(str, STEP_LIST)),
                        help="respaced step counts (default: %(default)s)")
    parser.add_argument("--samplers", default=",".join(SAMPLERS),
                        help="comma list of official, ddim, ddpm (default: %(default)s)")
    parser.add_argument("--checkpoint", default=None, metavar="DIR",
                        help="a trained BoDiffusion to use instead of training one")
    parser.set_defaults(max_sequences=DEFAULT_MAX_SEQUENCES)
    args = parser.parse_args(argv)
    try:
        step_list = _ints(args.step_list, "--step-list")
        samplers = [s.strip() for s in args.samplers.split(",") if s.strip()]
        if not samplers or any(s not in SAMPLERS for s in samplers):
            raise ValueError(f"--samplers {args.samplers!r}: choose from {', '.join(SAMPLERS)}")
    except ValueError as err:
        parser.error(str(err))
    if args.max_sequences == 0:
        args.max_sequences = None
    out = common.run_dir(args, NAME)
    data = common.data_dir(args)
    base = common.eval_options(args)
    extractor = runs.fid_extractor(data, base, progress=not args.quiet)

    if args.checkpoint:
        params, cfg, step_dir = E.load_model(args.checkpoint)
        if not models.is_denoiser(cfg.model):
            parser.error(f"--checkpoint {args.checkpoint}: an AvatarPoser has no sampler")
        train_info = {"checkpoint": str(step_dir)}
    else:
        model = recipes.bodiffusion_model(size=args.size, tiny_test=args.tiny_test)
        cfg = recipes.experiment_config(model, name="bodiffusion", data_root=str(data),
                                       budget_s=args.budget_s, size=args.size,
                                       tiny_test=args.tiny_test, batch_size=args.batch_size,
                                       lr=args.lr, seed=args.seed,
                                       train_steps=args.train_steps)
        params, cfg, train_info = runs.train_or_load(cfg, out / "bodiffusion",
                                                       retrain=args.retrain, label="BoDiffusion",
                                                       progress=not args.quiet)

    results, info = [], {}
    for sampler in samplers:
        for steps in step_list:
            label = f"{sampler} {steps}"
            options = E.EvalOptions(**{**vars_of(base), "steps": steps, "sampler": sampler})
            t0 = time.monotonic()
            try:
                result = runs.evaluate_model(params, cfg, data, options, method=label,
                                               extractor=extractor, progress=not args.quiet)
            except ValueError as err:  # e.g. a sampler that diverges (NaN) at this setting
                seconds = time.monotonic() - t0
                runs.say(f"[ddim_steps] {label}: FAILED ({err})", args)
                info[label] = {"sampler": sampler, "steps": steps, "error": str(err),
                               "seconds": round(seconds, 2)}
                continue
            seconds = time.monotonic() - t0
            results.append(result)
            frames = sum(int(s["frames"]) for s in result.per_sequence)
            info[label] = {"sampler": sampler, "steps": steps, "overall": result.overall,
                           "seconds": round(seconds, 2), "frames": frames,
                           "frames_per_s": round(frames / seconds, 1)}
            runs.say(f"[ddim_steps] {label}: MPJPE {result.overall['mpjpe_cm']:.2f} cm, "
                       f"jitter {result.overall['jitter_km_s3']:.2f} km/s^3 "
                       f"({seconds:.1f} s)", args)
    if not results:
        parser.error("every sampler setting failed (see the messages above)")

    ours = {r.method: r.overall for r in results}
    failed = {k: v["error"] for k, v in info.items() if "error" in v}
    timing = runs.simple_table(
        ["Sampler, steps", "reverse steps run", "sampling + metrics s", "frames/s"],
        [[label, _reverse_steps(v["sampler"], v["steps"]),
          f"{v['seconds']:.1f}" + (" (failed)" if "error" in v else ""),
          runs.fmt(v.get("frames_per_s"), 1)]
         for label, v in info.items()])
    pareto = _pareto_plot(info, out / "pareto.png")
    sections = [
        f"Data: `{data}` (test split, {results[0].overall['num_sequences']} sequences"
        + (f", first {base.max_frames} frames each" if base.max_frames else "") + "); "
        f"model: {models.display_name(cfg.model)} {type(cfg.model).__name__} "
        f"(W = {cfg.model.window}); "
        f"sizes: {args.size}" + (" (TINY TEST: numbers mean nothing)" if args.tiny_test else "")
        + ".\n",
        "## Quality by sampler and steps\n",
        metrics_markdown(ours, TABLE1_COLUMNS + ("geodesic_deg",), method_header="Sampler"),
        *(["## Failed settings\n", "\n".join(f"- {e}" for e in failed.values())]
          if failed else []),
        "## Time\n", timing,
        ("frames/s: test frames over the wall time of sampling them and their metrics, the "
         "first compile of each setting included; the Pareto plot (pareto.png) is MPJPE "
         "against it.\n" if pareto else ""),
        ("The paper samples with 50 DDIM steps (reported W = 41 protocol-1 result: MPJPE "
         "3.63 cm, Jitter 0.49 km/s^3).\n"),
    ]
    common.write_table(out, title="Sampling steps and sampler kind", sections=sections,
                       results={"run": common.describe_run(args, data), "train": train_info,
                                "options": base, "rows": info})
    return 0


def _pareto_plot(info: dict, path) -> bool:
    """pareto.png: MPJPE against frames/s, one line a sampler through its step counts."""
    try:
        from bodiff_jax.io.viz import require_matplotlib

        require_matplotlib()
    except Exception:  # noqa: BLE001  the plot is a bonus: keep the table
        return False
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from bodiff_jax.io import fileio

    fig = Figure(figsize=(6, 4.2), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for sampler in dict.fromkeys(v["sampler"] for v in info.values()):
        pts = [(v["frames_per_s"], v["overall"]["mpjpe_cm"], v["steps"]) for v in info.values()
               if v["sampler"] == sampler and "overall" in v]
        if not pts:
            continue
        xs, ys, ns = zip(*sorted(pts))
        ax.plot(xs, ys, "o-", label=sampler)
        for x, y, n in pts:
            ax.annotate(str(n), (x, y), textcoords="offset points", xytext=(3, 3), fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("frames/s (log)")
    ax.set_ylabel("MPJPE [cm]")
    ax.set_title("Sampling steps: accuracy against speed")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fileio.atomic_write(path, lambda f: fig.savefig(f, format="png"))
    return True


def vars_of(options: E.EvalOptions) -> dict:
    import dataclasses

    return {f.name: getattr(options, f.name) for f in dataclasses.fields(options)}


def _reverse_steps(sampler: str, steps: int) -> int:
    from bodiff_jax.diffusion import sampler as sampler_lib

    return int(sampler_lib.num_reverse_steps(sampler, steps))


if __name__ == "__main__":
    sys.exit(main())
