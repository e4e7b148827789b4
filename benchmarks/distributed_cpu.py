"""Two training processes with one core each against one process with the two cores: steps/s
of `bodiff train` (the tiny config's DiT 2 x 128, W = 41, on the bundled synthetic set) at the
same global batch, each way started as a user would start it:

- "2 proc x 1 core": two `bodiff train --coordinator 127.0.0.1:PORT --num-processes 2
  --process-id I` processes, each pinned to one core (taskset), one CPU device each (JAX's
  gloo collectives between them);
- "1 proc x 2 cores, 2 dev": one process on both cores with two CPU devices
  (XLA_FLAGS=--xla_force_host_platform_device_count=2): the same program, in one process;
- "1 proc x 2 cores, 1 dev": one process, one device, the per-device batch doubled (the same
  global batch, no cross-device reduction).

    python benchmarks/distributed_cpu.py [--steps 80] [--batch-size 16] [--rounds 2]

The ways are interleaved (--rounds times each) because the load of a shared machine drifts.
Prints the machine line (CPU model and SIMD flags, bodiff_jax.machine.describe), then for each
way the steps/s of every round (the median over the logged windows after the first step,
which compiles), and writes the table as JSON to --out when given.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def train_cmd(workdir: Path, steps: int, batch: int) -> list[str]:
    return [sys.executable, "-m", "bodiff_jax", "train", "--config", "tiny", "--workdir",
            str(workdir), "--quiet", "--train.num-steps", str(steps),
            "--train.batch-size", str(batch), "--train.time-budget-s", "none",
            "--train.log-every", "10", "--train.eval-every", "0", "--train.ckpt-every", "0",
            "--train.warmup-steps", "0"]


def env_for(devices: int) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "SLURM_", "OMPI_"))}
    return dict(env, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO),
                XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")


def steps_per_s(workdir: Path) -> float:
    records = [json.loads(ln) for ln in (workdir / "metrics.jsonl").read_text().splitlines()]
    rates = [r["steps_per_s"] for r in records if "steps_per_s" in r]
    return statistics.median(rates[1:] if len(rates) > 1 else rates)


def run_way(way: str, root: Path, steps: int, batch: int) -> float:
    workdir = Path(tempfile.mkdtemp(dir=root))
    if way == "2 proc x 1 core":
        port = free_port()
        procs = [subprocess.Popen(
            ["taskset", "-c", str(i)] + train_cmd(workdir, steps, batch)
            + ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id",
               str(i), "--init-timeout-s", "120"],
            cwd=REPO, env=env_for(1), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            text=True) for i in range(2)]
        errs = [p.communicate(timeout=1800)[1] for p in procs]
        if any(p.returncode for p in procs):
            raise SystemExit(f"{way} failed:\n" + "\n".join(e[-2000:] for e in errs))
    else:
        devices = 2 if way.endswith("2 dev") else 1
        per_device = batch if devices == 2 else 2 * batch
        proc = subprocess.run(train_cmd(workdir, steps, per_device), cwd=REPO,
                              env=env_for(devices), stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True, timeout=1800, check=False)
        if proc.returncode:
            raise SystemExit(f"{way} failed:\n{proc.stderr[-2000:]}")
    rate = steps_per_s(workdir)
    shutil.rmtree(workdir, ignore_errors=True)
    return rate


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=80)
    p.add_argument("--batch-size", type=int, default=16, help="per device of the 2-device ways")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)

    sys.path.insert(0, str(REPO))
    from bodiff_jax.data.prepare import prepare_synthetic_default
    from bodiff_jax.machine import describe

    prepare_synthetic_default(progress=False)  # once, before the timed runs
    print(f"machine: {describe()}", flush=True)
    ways = ("2 proc x 1 core", "1 proc x 2 cores, 2 dev", "1 proc x 2 cores, 1 dev")
    table: dict[str, list[float]] = {w: [] for w in ways}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for way in ways:
                t0 = time.monotonic()
                table[way].append(run_way(way, Path(tmp), args.steps, args.batch_size))
                print(f"round {r + 1} {way:>24}: {table[way][-1]:.2f} steps/s "
                      f"({time.monotonic() - t0:.0f} s wall with start-up)", flush=True)
    print(f"machine after: {describe()}")
    print(f"global batch {2 * args.batch_size}, {args.steps} steps; steps/s per round:")
    for way, rates in table.items():
        print(f"  {way:>24}: " + ", ".join(f"{x:.2f}" for x in rates)
              + f"  (median {statistics.median(rates):.2f})")
    if args.out is not None:
        args.out.write_text(json.dumps({"machine": describe(), "steps": args.steps,
                                        "global_batch": 2 * args.batch_size,
                                        "steps_per_s": table}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
