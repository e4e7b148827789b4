"""Fault injection: `prepare` and `train` are killed with SIGKILL at random points,
several times each, then finished; nothing may be lost or duplicated: the prepared arrays are
byte-identical to an uninterrupted run, training resumes to bitwise-equal parameters (CPU) and
metrics.jsonl holds every step once."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import seeding
from test_train import TESTS_DIR, assert_trees_equal, read_jsonl, tiny_config

from bodiff_jax.data import prepare, prepare_store
from tests.test_amass import amass_file

REPO = TESTS_DIR.parent
RNG = seeding.rng(1)  # the kill moments; the seed is printed on failure (conftest.py)


def _env(tmp_path: Path) -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), str(TESTS_DIR)]))
    # children reuse each other's compiled functions: kills land in the work, not in XLA
    env.update(JAX_COMPILATION_CACHE_DIR=str(tmp_path / "xla-cache"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    return env


def _run_and_kill(argv, env, log: Path, ready, timeout: float = 120.0) -> bool:
    """Starts argv, waits until ready() (or the end), sleeps a random moment and SIGKILLs it;
    returns whether it was killed (False: it finished first)."""
    with open(log, "a") as out:
        proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and proc.poll() is None and not ready():
                time.sleep(0.01)
            time.sleep(RNG.uniform(0.0, 0.15))
            if proc.poll() is not None:
                assert proc.returncode == 0, log.read_text()[-3000:]
                return False
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
            return True
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


# ----------------------------------------------------------------------------- prepare

PREPARE = textwrap.dedent("""
    import json, sys
    from bodiff_jax.data import prepare
    prepare.prepare_dataset(sys.argv[1], "default", sys.argv[2], splits=json.loads(sys.argv[3]),
                            progress=False)
""")


def _split_bytes(out: Path) -> dict[str, bytes]:
    return {f"{s}/{p.name}": p.read_bytes() for s in ("train", "test")
            for p in sorted((out / s).iterdir())}


def test_prepare_killed_at_random_points_gives_the_uninterrupted_output(tmp_path):
    root = tmp_path / "amass"
    names = [f"CMU/{i:02d}/s{i}_poses.npz" for i in range(10)]
    for i, rel in enumerate(names):
        amass_file(root / rel, 90 + 7 * i, 120 if i % 2 else 60, seed=i)
    splits = {"train": names[:7], "test": names[7:]}
    straight = tmp_path / "straight"
    prepare.prepare_dataset(root, "default", straight, splits=splits, progress=False)

    out = tmp_path / "killed"
    argv = [sys.executable, "-c", PREPARE, str(root), str(out), json.dumps(splits)]
    env = _env(tmp_path)
    kills = 0
    for _ in range(3):
        target = int(RNG.integers(0, len(names) + 1))  # cached sequences before the kill

        def ready(target=target):
            cache = out / "cache"
            return cache.is_dir() and sum(1 for _ in cache.rglob("*.npz")) >= target

        kills += _run_and_kill(argv, env, tmp_path / "prepare.log", ready)
    summary = prepare.prepare_dataset(root, "default", out, splits=splits, progress=False)
    assert kills >= 1
    assert summary.num_sequences == len(names) and not any(
        s.skipped or s.missing for s in summary.splits.values())
    assert _split_bytes(out) == _split_bytes(straight)
    cached = sorted(p.name for p in (out / "cache").rglob("*") if p.is_file())
    assert cached == sorted(p.name for p in (straight / "cache").rglob("*") if p.is_file())
    scratch = out / prepare_store.SCRATCH  # absent when the last run had nothing left to write
    assert not scratch.exists() or not list(scratch.iterdir())


# ----------------------------------------------------------------------------- train

TRAIN = textwrap.dedent("""
    import sys
    from bodiff_jax.training import train
    from test_train import SPLITS, tiny_config
    train.train_and_evaluate(tiny_config(num_steps=int(sys.argv[2]), ckpt_every=1, log_every=1),
                             sys.argv[1], splits=SPLITS)
""")


def _last_step(work: Path) -> int:
    ck = work / "checkpoints"
    steps = [int(p.name) for p in ck.iterdir() if p.name.isdigit()] if ck.is_dir() else []
    return max(steps, default=0)


def _final_state(work: Path, cfg):
    from test_checkpoint import make_state

    from bodiff_jax.training import checkpoint as ckpt

    _, abstract = make_state(cfg)
    store = ckpt.CheckpointStore(work / "checkpoints")
    try:
        restored = store.restore_latest(abstract, cfg)
        assert store.reports == [], store.reports  # every step it left is verified
    finally:
        store.close()
    return restored


def test_train_killed_at_random_points_resumes_bitwise(tmp_path):
    target = 7
    work, straight = tmp_path / "killed", tmp_path / "straight"
    env = _env(tmp_path)
    log = tmp_path / "train.log"
    # the uninterrupted run first: it also fills the compilation cache for the others
    subprocess.run([sys.executable, "-c", TRAIN, str(straight), str(target)], cwd=REPO, env=env,
                   check=True, stdout=open(log, "a"), stderr=subprocess.STDOUT)  # noqa: SIM115
    argv = [sys.executable, "-c", TRAIN, str(work), str(target)]
    kills = 0
    for _ in range(3):
        start = _last_step(work)
        if start >= target:
            break
        goal = start + int(RNG.integers(1, 3))  # kill after 1-2 more checkpoints, mid-step
        kills += _run_and_kill(argv, env, log, lambda goal=goal: _last_step(work) >= goal)
    subprocess.run(argv, cwd=REPO, env=env, check=True, stdout=open(log, "a"),  # noqa: SIM115
                   stderr=subprocess.STDOUT)
    assert kills >= 1
    cfg = tiny_config(num_steps=target, ckpt_every=1, log_every=1)
    resumed, reference = _final_state(work, cfg), _final_state(straight, cfg)
    assert resumed.step == reference.step == target
    assert_trees_equal(resumed.state, reference.state)
    logged = [r["step"] for r in read_jsonl(work / "metrics.jsonl") if "loss" in r]
    assert logged == list(range(1, target + 1))  # nothing lost, nothing twice
    losses = {r["step"]: r["loss"] for r in read_jsonl(work / "metrics.jsonl")}
    assert losses == {r["step"]: r["loss"] for r in read_jsonl(straight / "metrics.jsonl")}
