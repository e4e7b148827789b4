"""Online Streamer fast modes: per-frame latency, and accuracy against the 50-step sampler.

    python benchmarks/streamer_fast.py                    # latency + accuracy (trains ~2 min once)
    python benchmarks/streamer_fast.py --no-accuracy      # latency of the official-size DiT only
    python benchmarks/streamer_fast.py --sequences 4 --frames 240 --budget-s 120

The budget is 16.7 ms a frame (60 fps). The Streamer (bodiff_jax.inference.sequence) keeps the last 41
sparse frames and samples that window per push (stride 1, causal). Modes (`MODES`):
  paper 50      50 respaced steps (49 network calls a push), cold start: the paper's setting
  10 cold       10 steps from noise each push (9 calls for "official")
  fast          10-step schedule, warm start from the previous window's result, re-noised to
                the last respaced step: ONE network call a push (warm_start_frac 0.1)
  fast-bf16     the same with bfloat16 GEMM operands (compute_dtype="bfloat16")
1. Latency: the official-size DiT (21.9 M, random init; latency does not depend on the
   weights), time of push + copying the pose to the host, per frame after the compiling
   first pushes; mean, p50, p95.
2. Accuracy: trained weights are needed for errors to mean anything, and the official-size
   model cannot be trained on this CPU, so a CPU-size BoDiffusion (experiments/common.py:
   DiT 160 x 2, x0 prediction) is trained for --budget-s seconds on the bundled synthetic set
   (once; reused from --workdir afterwards). On the first --sequences test sequences (first
   --frames frames): the offline 50-step sampler (sample_sequence, stride 20) and each
   streaming mode, measured against the ground truth (MPJRE deg, MPJPE cm, jitter km/s^3,
   as in evaluate.py: FK + head alignment) and against the 50-step sampler itself (mean
   joint-rotation angle, MPJPE between the two). The small model's latency is printed too.
Prints the machine and the load average: on a shared machine the figures are upper bounds.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bodiff_jax.inference.streamer import STREAMER_MODES
from bodiff_jax.machine import describe, load_average

# name -> (steps, warm_start, warm_start_frac, compute_dtype)
MODES = {
    "paper 50": (50, False, 1.0, "float32"),
    "10 cold": (10, False, 1.0, "float32"),
    **{  # the documented presets (inference.streamer.STREAMER_MODES)
        name: (m["steps"], m["warm_start"], m.get("warm_start_frac", 1.0), m["compute_dtype"])
        for name, m in STREAMER_MODES.items()
        if name != "paper"
    },
}
BUDGET_MS = 1000.0 / 60.0


def make_streamer(params, config, mode: str, diffusion_config=None):
    import jax

    from bodiff_jax.inference.streamer import Streamer

    if mode in STREAMER_MODES:  # the documented presets, exactly as users get them
        return Streamer.for_mode(params, config, mode, key=jax.random.key(1),
                                 diffusion_config=diffusion_config)  # fmt: skip
    steps, warm, frac, dtype = MODES[mode]
    return Streamer(params, config, steps=steps, warm_start=warm, warm_start_frac=frac,
                    compute_dtype=dtype, key=jax.random.key(1),
                    diffusion_config=diffusion_config)  # fmt: skip


def stream(streamer, sparse: np.ndarray, *, warmup: int = 2):
    """Push every frame; (poses (T, 22, 6), per-push ms after `warmup` compiling pushes).
    The streamer is reset afterwards so that the timed pushes run on compiled programs:
    the warm-up pushes are repeated from a fresh start."""
    for f in sparse[:warmup]:
        np.asarray(streamer.push(f))
    streamer.reset()
    poses, ms = [], []
    for k, f in enumerate(sparse):
        t0 = time.perf_counter()
        pose = np.asarray(streamer.push(f))
        if k > 0:  # the first push of a stream runs the cold chain
            ms.append(1e3 * (time.perf_counter() - t0))
        poses.append(pose)
    return np.stack(poses), np.asarray(ms)


def fmt_ms(ms: np.ndarray) -> str:
    ok = "meets" if np.percentile(ms, 50) <= BUDGET_MS else "misses"
    return (
        f"mean {ms.mean():7.1f}  p50 {np.percentile(ms, 50):7.1f}  "
        f"p95 {np.percentile(ms, 95):7.1f} ms  (n={ms.size}; p50 {ok} 16.7 ms)"
    )


def bench_latency(frames: int, modes) -> None:
    import jax

    from bodiff_jax import models

    config = models.DiTConfig.official()
    params = jax.jit(models.init_params, static_argnums=1)(jax.random.key(0), config)
    rng = np.random.default_rng(0)
    sparse = (rng.standard_normal((frames + 1, 54)) * 0.3).astype(np.float32)
    print(
        f"\n[latency] official-size DiT ({models.count_params(params) / 1e6:.2f} M, random "
        f"init), {frames} pushes per mode; load {load_average():.1f}"
    )
    for mode in modes:
        n = min(frames, 6) if MODES[mode][0] >= 50 else frames  # 49 calls a push: a few
        t0 = time.perf_counter()
        st = make_streamer(params, config, mode)
        _, ms = stream(st, sparse[: n + 1])
        print(
            f"  {mode:10s} {fmt_ms(ms)}  [setup+compile+run {time.perf_counter() - t0:.0f} s]",
            flush=True,
        )
    if "fast" in modes:  # what `bodiff stream` runs for a model trained here
        from bodiff_jax.inference.tracker_fit import FittedStreamer

        t0 = time.perf_counter()
        st = FittedStreamer(make_streamer(params, config, "fast"))
        _, ms = stream(st, sparse[: frames + 1])
        print(
            f"  {'fast + fit':10s} {fmt_ms(ms)}  [setup+compile+run {time.perf_counter() - t0:.0f} s]"
            "  (tracker fit per frame: bodiff_jax.inference.tracker_fit.FittedStreamer)",
            flush=True,
        )
    print(f"  load average now {load_average():.1f}")


def _placed(rot6d, sparse, offsets):
    from bodiff_jax.inference.placement import place_prediction

    return place_prediction(rot6d, sparse, offsets)


def bench_accuracy(args) -> None:
    import jax

    from bodiff_jax.evaluation import evaluate as E
    from bodiff_jax.inference import sequence as inference
    from bodiff_jax.evaluation import metrics
    from bodiff_jax.geometry import rotations
    from bodiff_jax import runs
    from bodiff_jax.configs import recipes
    from bodiff_jax.data.splits import open_split

    data = E.resolve_data_dir(None)
    model = recipes.bodiffusion_model(size="cpu")
    exp = recipes.experiment_config(model, name="streamer_fast", data_root=data,
                                   budget_s=args.budget_s)  # fmt: skip
    params, exp, info = runs.train_or_load(exp, args.workdir)
    cfg, dc = exp.model, exp.diffusion
    split = open_split(data, "test")
    offsets = None
    print(
        f"\n[accuracy] CPU-size BoDiffusion (DiT {cfg.width} x {cfg.depth}, predict "
        f"{dc.predict}), {info['steps']} training steps"
        f"{' (reused)' if info.get('reused') else ''}; synthetic test split, "
        f"{args.sequences} sequences x <= {args.frames} frames; load {load_average():.1f}"
    )
    rows: dict[str, list[dict]] = {}
    lat: dict[str, list[np.ndarray]] = {}
    for i in range(min(args.sequences, len(split))):
        seq = split.sequence(i)
        sparse = np.asarray(seq["sparse"][: args.frames], np.float32)
        gt_pos = np.asarray(seq["positions"][: args.frames])
        gt_aa = np.asarray(seq["pose_aa"][: args.frames])
        offline = np.asarray(
            inference.sample_sequence(
                params, cfg, sparse, jax.random.key(i), steps=50, stride=20, diffusion_config=dc
            )
        )
        off_placed = _placed(offline, sparse, offsets)
        preds = {"offline 50 (stride 20)": (offline, None)}
        for mode in MODES:
            st = make_streamer(params, cfg, mode, dc)
            poses, ms = stream(st, sparse)
            preds[f"stream {mode}"] = (poses, ms)
        for name, (rot6d, ms) in preds.items():
            placed = _placed(rot6d, sparse, offsets)
            m = metrics.motion_metrics(placed["positions"], placed["pose_aa"], gt_pos, gt_aa)
            ra = rotations.sixd_to_matrix(rot6d)
            rb = rotations.sixd_to_matrix(offline)
            m["vs50_deg"] = float(np.degrees(np.mean(np.asarray(rotations.geodesic_angle(ra, rb)))))
            m["vs50_cm"] = float(
                100
                * np.mean(np.linalg.norm(placed["positions"] - off_placed["positions"], axis=-1))
            )
            rows.setdefault(name, []).append(m)
            if ms is not None:
                lat.setdefault(name, []).append(ms)
    print(
        f"  {'method':26s} {'MPJRE deg':>9s} {'MPJPE cm':>9s} {'jitter':>7s} "
        f"{'vs 50-step: deg':>15s} {'cm':>6s} {'ms/frame p50':>12s}"
    )
    for name, ms_list in rows.items():
        mean = {k: float(np.mean([r[k] for r in ms_list])) for k in ms_list[0]}
        p50 = f"{np.percentile(np.concatenate(lat[name]), 50):12.2f}" if name in lat else " " * 12
        print(
            f"  {name:26s} {mean['mpjre_deg']:9.2f} {mean['mpjpe_cm']:9.2f} "
            f"{mean['jitter_km_s3']:7.1f} {mean['vs50_deg']:15.2f} {mean['vs50_cm']:6.2f} {p50}"
        )
    print(
        "  (vs 50-step: against the offline 50-step sampler's own output, same weights;"
        " jitter in km/s^3; GT jitter "
        f"{np.mean([r['gt_jitter_km_s3'] for r in next(iter(rows.values()))]):.1f})"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=240, help="frames per sequence (accuracy)")
    ap.add_argument("--latency-frames", type=int, default=60, help="pushes per latency mode")
    ap.add_argument("--sequences", type=int, default=4, help="test sequences (accuracy)")
    ap.add_argument("--budget-s", type=float, default=120.0, help="training budget (once)")
    ap.add_argument("--workdir", default=str(REPO / "runs" / "benchmarks" / "streamer_fast"))
    ap.add_argument("--no-accuracy", action="store_true")
    ap.add_argument("--no-latency", action="store_true")
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    args = ap.parse_args(argv)
    print("machine:", describe())
    print(f"load average at start: {load_average():.1f} (a shared machine: figures are upper bounds)")
    if not args.no_latency:
        bench_latency(args.latency_frames, args.modes)
    if not args.no_accuracy:
        bench_accuracy(args)
    print(f"\nload average at end: {load_average():.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
