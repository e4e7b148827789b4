"""Streaming latency: per-frame compute of `inference.Streamer` and end-to-end through
`bodiff stream`.

    python benchmarks/stream_latency.py                  # tiny + official DiT, e2e with tiny
    python benchmarks/stream_latency.py --quick          # fewer frames, official fast mode only
    python benchmarks/stream_latency.py --no-official

1. Compute: a Streamer (random init; tiny and official-size DiT) is pushed the sparse frames of
   a synthetic motion one at a time; the time of push + copying the pose to the host is taken
   per frame after a compiling warm-up (cold and warm-start programs), over settings from the
   paper's 50 steps to few-step warm-started fast modes.
2. End-to-end: `python -m bodiff_jax stream --random-tiny` runs as a subprocess reading JSON
   lines on stdin; the benchmark writes one tracker line, waits for its pose line on stdout,
   and takes the time between (closed loop: no queueing), after the command has compiled.
   It includes JSON parsing, the adapter, the signal, the model, FK and JSON writing, and the
   pipe round trip.

Prints the machine and the load average: on a shared, loaded machine the figures are upper
bounds (they vary run to run with the other jobs).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bodiff_jax.machine import describe, load_average

# (steps, warm_start, warm_start_frac): the paper's 50 steps, then fast modes
SETTINGS = [(50, False, 0.3), (10, False, 0.3), (10, True, 0.3), (5, True, 0.4)]


def _stats(ms: list[float]) -> str:
    a = np.asarray(ms)
    return (f"mean {a.mean():8.1f}  p50 {np.percentile(a, 50):8.1f}  "
            f"p95 {np.percentile(a, 95):8.1f}  (n={a.size})")


def _sparse_frames(n: int) -> np.ndarray:
    from bodiff_jax.geometry import tracking
    from bodiff_jax.vr import synthetic as vsyn

    motion = vsyn.synthetic_motion(seed=0, seconds=max(1.0, (n + 2) / 60))
    return np.asarray(tracking.sparse_signal(motion["global_rotmats"],
                                             motion["positions"]), np.float32)


def bench_compute(name: str, cfg, frames: int, settings) -> None:
    import jax

    from bodiff_jax import models
    from bodiff_jax.inference.streamer import Streamer

    params = models.init_params(jax.random.key(0), cfg)
    sparse = _sparse_frames(frames + 2)
    print(f"\n[{name}] {models.count_params(params) / 1e6:.2f} M parameters, window {cfg.window}")
    for steps, warm, frac in settings:
        st = Streamer(params, cfg, steps=steps, warm_start=warm, warm_start_frac=frac,
                      key=jax.random.key(1))
        t0 = time.perf_counter()
        np.asarray(st.push(sparse[0]))
        if warm:
            np.asarray(st.push(sparse[1]))
        compile_s = time.perf_counter() - t0
        st.reset()
        ms = []
        for f in sparse[:frames]:
            t = time.perf_counter()
            np.asarray(st.push(f))
            ms.append((time.perf_counter() - t) * 1e3)
        if warm:
            ms = ms[1:]  # the first push of a stream runs the full cold chain
        label = f"steps {steps:2d}" + (f", warm start {frac:g}" if warm else ", cold        ")
        print(f"  {label}: per-frame ms {_stats(ms)}  first calls {compile_s:.1f} s")


def bench_end_to_end(frames: int, steps: int, warm: bool) -> None:
    from bodiff_jax import vr
    from bodiff_jax.vr import session
    from bodiff_jax.vr import synthetic as vsyn

    motion = vsyn.synthetic_motion(seed=0, seconds=max(1.0, (frames + 2) / 60))
    ad = vr.DeviceAdapter(vr.convention("openxr"))
    p, q = vsyn.device_poses_from_motion(ad, motion["global_rotmats"], motion["positions"])
    lines = session.session_jsonl_lines(motion["times"], p, q, quat_order="xyzw", digits=6)
    cmd = [sys.executable, "-m", "bodiff_jax", "stream", "--random-tiny", "--steps", str(steps),
           "--latency-every", "0"] + (["--warm-start"] if warm else [])
    proc = subprocess.Popen(cmd, cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, bufsize=1)
    try:
        t_start = time.perf_counter()
        proc.stdin.write(lines[0] + "\n")  # frame 0: no pose (no velocity yet)
        proc.stdin.flush()
        ms = []
        for k in range(1, min(frames, len(lines))):
            t = time.perf_counter()
            proc.stdin.write(lines[k] + "\n")
            proc.stdin.flush()
            out = proc.stdout.readline()
            if not out:
                raise RuntimeError(f"bodiff stream ended early: {proc.stderr.read()[-2000:]}")
            ms.append((time.perf_counter() - t) * 1e3)
            if k == 1:
                startup = time.perf_counter() - t_start
            assert json.loads(out)["frame"] == k
        proc.stdin.close()
        proc.wait(timeout=60)
        summary = [ln for ln in proc.stderr.read().splitlines() if "poses;" in ln]
    finally:
        if proc.poll() is None:
            proc.kill()
    label = f"steps {steps:2d}" + (", warm start 0.3" if warm else ", cold")
    print(f"  tiny, {label}: end-to-end ms {_stats(ms[3:])}  (start-up + compile {startup:.1f} s)")
    if summary:
        print(f"    command's own summary: {summary[-1].split('poses;', 1)[1].split('; input')[0]}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=120, help="frames per tiny setting")
    ap.add_argument("--official-frames", type=int, default=8, help="frames per official setting")
    ap.add_argument("--no-official", action="store_true")
    ap.add_argument("--quick", action="store_true", help="40 tiny frames; official fast modes only")
    args = ap.parse_args(argv)
    from bodiff_jax.models import DiTConfig

    print("machine:", describe())
    print("caveat: a shared machine; other jobs' load inflates these figures (upper bounds).")
    tiny_frames = 40 if args.quick else args.frames
    bench_compute("tiny DiT", DiTConfig.tiny(), tiny_frames, SETTINGS)
    if not args.no_official:
        settings = SETTINGS[2:] if args.quick else SETTINGS
        bench_compute("official-size DiT", DiTConfig.official(), args.official_frames, settings)
    print("\n[end-to-end through `bodiff stream` (stdin -> stdout, closed loop)]")
    for steps, warm in ((50, False), (10, True)):
        bench_end_to_end(tiny_frames, steps, warm)
    print("\nload average at the end:", f"{load_average():.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
