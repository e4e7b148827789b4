"""Load on the live stream: the highest sustained UDP input rate at which no frame is lost, and
a soak at a fixed rate (peak RSS and latency p95 at the start and at the end).

    python benchmarks/stream_load.py                       # rate search: demo + official size
    python benchmarks/stream_load.py --trial-seconds 2 --sizes demo
    python benchmarks/stream_load.py --soak                # 10 minutes at 60 Hz, demo size
    python benchmarks/stream_load.py --soak --seconds 60 --size official

The stream is `bodiff stream --udp`'s own loop, in this process (`sources.UdpSource` ->
`device_frame_batches` -> `stream_batches` with the skip policy, --max-backlog 3 as the
command's default -> `StreamPipeline`), on a
Streamer with random weights (latency does not depend on the weights) of the demo size (the
DiT `bodiff demo` trains, `recipes.bodiffusion_model()`, 160 x 2) or the official size (12 x
384), in fast mode (one network call a frame), plain or with the tracker fit
(`tracker_fit.FittedStreamer`, as `--fit-trackers on`). A sender in a separate process (no GIL
shared) sends a recorded synthetic session over loopback UDP at R records a second, whose
timestamps are 60 Hz frames: above 60 Hz it is a replay faster than real time, every record
a frame the model must run (the grid is 60 fps of the records' clock).

Rate search: trials of --trial-seconds at rates from --start-rate up by x1.25 until one
loses a frame (dropped by the skip policy, or missing from the input: kernel drops or
timestamp gaps) in each of 1 + --retries attempts; the highest lossless rate is reported with the p95 latency (scheduled send
to pose out) of that trial.

Prints the machine line (`bodiff_jax.machine.describe`) and the load average: on a shared,
loaded machine the rates are lower bounds and the latencies upper bounds.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bodiff_jax.machine import describe, load_average, peak_rss_mib, reset_peak_rss  # noqa: E402

# The sender: stdlib only (starts in milliseconds), prints its monotonic start, then sends
# line k at start + k / rate.
SENDER = r"""
import socket, sys, time
host, port, rate, path = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
lines = [ln.encode() for ln in open(path).read().splitlines()]
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
start = time.monotonic() + 0.2
print(repr(start), flush=True)
for k, line in enumerate(lines):
    delay = start + k / rate - time.monotonic()
    if delay > 0:
        time.sleep(delay)
    s.sendto(line, (host, port))
"""


def session_file(seconds: float, directory: str) -> tuple[str, int]:
    """A synthetic session (60 Hz records, openxr) written to a file: (path, records)."""
    from bodiff_jax import vr
    from bodiff_jax.vr import session
    from bodiff_jax.vr import synthetic as vsyn

    motion = vsyn.synthetic_motion(seed=0, seconds=seconds)
    ad = vr.DeviceAdapter(vr.convention("openxr"))
    p, q = vsyn.device_poses_from_motion(ad, motion["global_rotmats"], motion["positions"])
    lines = session.session_jsonl_lines(motion["times"], p, q, quat_order="xyzw", digits=6)
    path = os.path.join(directory, f"session_{seconds:g}.jsonl")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return path, len(lines)


def make_streamer(size: str, fit: bool):
    import jax

    from bodiff_jax import models
    from bodiff_jax.inference import tracker_fit
    from bodiff_jax.configs import recipes
    from bodiff_jax.inference.streamer import Streamer
    from bodiff_jax.vr.pipeline import warm_up

    cfg = recipes.bodiffusion_model(size="paper" if size == "official" else "cpu")
    dc = recipes.diffusion_config(size="paper" if size == "official" else "cpu")
    params = models.init_params(jax.random.key(0), cfg)
    st = Streamer.for_mode(params, cfg, "fast", key=jax.random.key(1), diffusion_config=dc)
    if fit:
        st = tracker_fit.FittedStreamer(st)
    compile_s = warm_up(st, 2)
    return st, compile_s, models.count_params(params)


def run_trial(streamer, path: str, rate: float, n: int, *, keep: int = 3, settle_s: float = 1.0,
              on_pose=None) -> dict:
    """One run of the stream loop on `n` records sent at `rate`: counts and latencies."""
    from bodiff_jax import vr
    from bodiff_jax.vr import pipeline, records, sources

    streamer.reset()
    pipe = pipeline.StreamPipeline(streamer, vr.DeviceAdapter(vr.convention("openxr")))
    msgs = records.Messages()
    idle = sources.IdleClock(1.0)
    src = sources.UdpSource("127.0.0.1:0", idle=idle)
    parser = records.RecordParser(quat_order="xyzw", messages=msgs)
    rs = vr.Resampler(fps=60.0, lookahead=0.0, on_message=lambda m: msgs(m, "tracking changes"))
    counts = sources.InputCounts()
    stats = pipeline.StreamStats(input=counts)
    sender = subprocess.Popen([sys.executable, "-c", SENDER, src.address[0], str(src.address[1]),
                               str(rate), path], stdout=subprocess.PIPE, text=True)
    start = float(sender.stdout.readline())
    latency = []
    # losses count from frame `settle` on: the first push after a reset runs the whole cold
    # chain (all steps, not the one warm call), a start-up cost every stream pays once
    settle = max(5, int(round(rate * settle_s)))
    base: list[int] | None = None
    batches = sources.device_frame_batches(iter(src), parser, rs, fmt="jsonl", pending=src.pending,
                                           idle=idle, counts=counts,
                                           kernel_dropped=lambda: src.kernel_dropped)
    for rec in pipeline.stream_batches(pipe, batches, policy="skip", keep=keep, stats=stats,
                                       on_message=lambda m: msgs(m, "overload")):
        now = time.monotonic()
        if base is None and rec.frame >= settle:
            base = [rec.dropped, rec.input_lost]
        if base is not None:
            latency.append((now - (start + rec.frame / rate)) * 1e3)
        if on_pose is not None:
            on_pose(rec, now)
    sender.wait(timeout=60)
    base = base or [stats.dropped, stats.input_lost]
    dropped, input_lost = stats.dropped - base[0], stats.input_lost - base[1]
    never = max(0, (n - 1) - stats.poses - stats.dropped)  # frames neither posed nor dropped
    return {"rate": rate, "poses": stats.poses, "dropped": dropped, "input_lost": input_lost,
            "start_dropped": base[0], "kernel": counts.kernel_dropped,
            "lost": dropped + input_lost + never, "latency_ms": np.asarray(latency)}


def _p95(a) -> float:
    return float(np.percentile(a, 95)) if len(a) else float("nan")


def rate_search(size: str, fit: bool, args, directory: str) -> None:
    streamer, compile_s, n_params = make_streamer(size, fit)
    label = f"{size} ({n_params / 1e6:.2f} M), fast" + (" + tracker fit" if fit else "")
    print(f"\n[{label}] compiled in {compile_s:.1f} s", flush=True)
    rate, best = args.start_rate, None
    while rate <= args.max_rate:
        n = max(int(rate * args.trial_seconds), 30)
        path, total = session_file(n / 60.0, directory)
        for attempt in range(args.retries + 1):  # a rate fails when every attempt lost frames
            r = run_trial(streamer, path, rate, total, keep=args.max_backlog)
            print(f"  {rate:7.1f} records/s ({total} records): {r['poses']} poses; after the "
                  f"first second {r['dropped']} dropped (before: {r['start_dropped']}), "
                  f"{r['input_lost']} input lost (kernel "
                  f"{r['kernel']}); latency p95 {_p95(r['latency_ms']):.1f} ms"
                  + (f" (attempt {attempt + 1})" if attempt else ""), flush=True)
            if not r["lost"]:
                break
        if r["lost"]:
            break
        best = r
        rate *= 1.25
    if best is None:
        print(f"  => frames lost even at {args.start_rate:g} records/s")
    else:
        print(f"  => highest lossless rate tried: {best['rate']:.1f} records/s "
              f"({best['rate'] / 60:.2f}x real time), latency p95 "
              f"{_p95(best['latency_ms']):.1f} ms", flush=True)


def soak(args, directory: str) -> None:
    streamer, compile_s, n_params = make_streamer(args.size, args.fit)
    print(f"\n[soak: {args.size} ({n_params / 1e6:.2f} M), fast"
          + (" + tracker fit" if args.fit else "") + f", {args.rate:g} Hz for {args.seconds:g} s]"
          f" compiled in {compile_s:.1f} s", flush=True)
    path, total = session_file(args.seconds * args.rate / 60.0, directory)
    window = max(1, int(args.window_seconds * args.rate))
    marks: dict = {}
    reset_peak_rss()

    def on_pose(rec, now):
        if rec.frame == window:
            marks["start_peak"] = peak_rss_mib()
    r = run_trial(streamer, path, args.rate, total, keep=args.max_backlog, on_pose=on_pose)
    lat = r["latency_ms"]
    end_peak = peak_rss_mib()
    print(f"  {r['poses']} poses of {total} records; {r['dropped']} dropped, "
          f"{r['input_lost']} input lost (kernel {r['kernel']})")
    print(f"  start (first {args.window_seconds:g} s): latency p95 {_p95(lat[:window]):.1f} ms, "
          f"peak RSS {marks.get('start_peak', float('nan')):.1f} MiB")
    print(f"  end (last {args.window_seconds:g} s):    latency p95 {_p95(lat[-window:]):.1f} ms, "
          f"peak RSS {end_peak:.1f} MiB")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", nargs="+", default=["demo", "official"],
                    choices=("demo", "official"), help="rate search: model sizes")
    ap.add_argument("--no-fit", action="store_true", help="rate search: fast mode only")
    ap.add_argument("--trial-seconds", type=float, default=6.0,
                    help="rate search: seconds of input per trial")
    ap.add_argument("--start-rate", type=float, default=15.0, help="rate search: first rate")
    ap.add_argument("--max-rate", type=float, default=3000.0, help="rate search: last rate")
    ap.add_argument("--retries", type=int, default=1,
                    help="rate search: trials more at a rate that lost frames (a load spike "
                    "on a shared machine is not the rate's limit)")
    ap.add_argument("--max-backlog", type=int, default=3,
                    help="the skip policy's frames kept of a batch (bodiff stream's default)")
    ap.add_argument("--soak", action="store_true", help="the soak instead of the rate search")
    ap.add_argument("--seconds", type=float, default=600.0, help="soak: duration")
    ap.add_argument("--rate", type=float, default=60.0, help="soak: records a second")
    ap.add_argument("--size", default="demo", choices=("demo", "official"), help="soak: model")
    ap.add_argument("--fit", action="store_true", help="soak: with the tracker fit")
    ap.add_argument("--window-seconds", type=float, default=60.0,
                    help="soak: the start and end windows the figures are taken over")
    args = ap.parse_args(argv)
    args.window_seconds = min(args.window_seconds, args.seconds / 3)
    print("machine:", describe())
    print("caveat: a shared machine; other jobs' load lowers these rates and raises the "
          "latencies.", flush=True)
    with tempfile.TemporaryDirectory() as directory:
        if args.soak:
            soak(args, directory)
        else:
            for size in args.sizes:
                for fit in (False,) if args.no_fit else (False, True):
                    rate_search(size, fit, args, directory)
    print(f"\nload average at the end: {load_average():.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
