"""Checkpoints: round trip, config carried, damaged steps skipped, mismatches, SIGKILL resume.

Most tests build a TrainState eagerly and save / restore it directly (no compilation); one
test trains in a subprocess, kills it with SIGKILL and resumes here.
"""

from __future__ import annotations

import dataclasses
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest
import seeding
from test_train import SPLITS, TESTS_DIR, assert_trees_equal, tiny_config

from bodiff_jax.training import checkpoint as ckpt
from bodiff_jax.training import train
from bodiff_jax.training import steps
from bodiff_jax.models import DiTConfig

REPO = TESTS_DIR.parent


def make_state(config, seed: int = 0):
    """An eager TrainState for `config` (params perturbed so EMA != params) and its abstract."""
    opt = steps.make_optimizer(config.train)
    state = steps.init_train_state(jax.random.key(seed), steps.make_init_fn(config), opt)
    state = state._replace(params=jax.tree.map(lambda p: p + 1.0, state.params))
    return state, jax.eval_shape(lambda: state)


def save_steps(directory: Path, config, steps=(1, 2), keep: int = 3):
    store = ckpt.CheckpointStore(directory, keep=keep)
    states = {}
    for step in steps:
        state, abstract = make_state(config, seed=step)
        state = state._replace(step=np.int32(step))
        store.save(step, state, config, {"seed": 0, "batch_index": step})
        states[step] = state
    store.close()
    return states, abstract


def test_save_restore_round_trip_with_data_state(tmp_path):
    cfg = tiny_config()
    states, abstract = save_steps(tmp_path / "ck", cfg)
    store = ckpt.CheckpointStore(tmp_path / "ck")
    restored = store.restore_latest(abstract, cfg)
    assert restored.step == 2 and restored.config == cfg
    assert restored.data_state == {"seed": 0, "batch_index": 2}
    assert_trees_equal(restored.state, states[2])
    assert store.reports == []


def test_keeps_only_the_last_k(tmp_path):
    save_steps(tmp_path / "ck", tiny_config(), steps=(1, 2, 3, 4), keep=2)
    assert ckpt.CheckpointStore(tmp_path / "ck").steps() == [3, 4]


def test_load_inference_checkpoint_needs_only_the_step_directory(tmp_path):
    cfg = tiny_config()
    states, _ = save_steps(tmp_path / "work" / "checkpoints", cfg)
    alone = tmp_path / "copied_elsewhere"
    shutil.copytree(tmp_path / "work" / "checkpoints" / "2", alone)
    shutil.rmtree(tmp_path / "work")
    ema, params, loaded_cfg, *_ = ckpt.load_inference_checkpoint(alone)
    assert loaded_cfg == cfg
    assert_trees_equal(ema, states[2].ema_params)
    assert_trees_equal(params, states[2].params)


def test_load_inference_checkpoint_from_workdir_takes_the_newest(tmp_path):
    cfg = tiny_config()
    states, _ = save_steps(tmp_path / "checkpoints", cfg)
    _, params, *_ = ckpt.load_inference_checkpoint(tmp_path)
    assert_trees_equal(params, states[2].params)
    with pytest.raises(FileNotFoundError, match="no committed checkpoint"):
        ckpt.load_inference_checkpoint(tmp_path / "checkpoints" / "2" / "data")


def test_relative_paths_load_and_restore(tmp_path, monkeypatch):
    # Orbax rejects relative paths; users type them (`bodiff sample runs/x`), so both loaders
    # must resolve them rather than report every step as damaged.
    cfg = tiny_config()
    states, abstract = save_steps(tmp_path / "work" / "checkpoints", cfg)
    monkeypatch.chdir(tmp_path)
    _, params, *_ = ckpt.load_inference_checkpoint(Path("work"))
    assert_trees_equal(params, states[2].params)
    restored = ckpt.restore_step_dir(Path("work/checkpoints/1"), abstract, cfg)
    assert_trees_equal(restored.state, states[1])


def _truncate_largest(step_dir: Path) -> Path:
    victim = max((p for p in step_dir.rglob("*") if p.is_file() and "ocdbt.process" in str(p)),
                 key=lambda p: p.stat().st_size)
    with open(victim, "r+b") as f:
        f.truncate(victim.stat().st_size // 2)
    return victim


def _delete_array_file(step_dir: Path) -> Path:
    # the largest file of params/ holds the array data (smaller ones are OCDBT index nodes,
    # some of which a restore never reads: only the manifest notices those)
    victim = max((p for p in (step_dir / "params").rglob("*") if p.is_file()),
                 key=lambda p: p.stat().st_size)
    victim.unlink()
    return victim


def _flip_a_byte(step_dir: Path) -> Path:
    victim = next(p for p in sorted((step_dir / "opt").rglob("*"))
                  if p.is_file() and "/d/" in str(p))
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))
    return victim


@pytest.mark.parametrize("damage", [_truncate_largest, _delete_array_file, _flip_a_byte])
def test_damaged_latest_step_is_reported_skipped_and_quarantined(tmp_path, damage, capsys):
    cfg = tiny_config()
    states, abstract = save_steps(tmp_path / "ck", cfg)
    damage(tmp_path / "ck" / "2")
    store = ckpt.CheckpointStore(tmp_path / "ck")
    restored = store.restore_latest(abstract, cfg)
    assert restored.step == 1
    assert_trees_equal(restored.state, states[1])
    assert any("step 2 is damaged" in r for r in store.reports), store.reports
    assert "step 2 is damaged" in capsys.readouterr().err
    assert store.steps() == [1]  # moved out of the way, so step 2 can be written again
    assert len(list((tmp_path / "ck.corrupt").iterdir())) == 1


def test_step_without_manifest_falls_back_when_orbax_cannot_read_it(tmp_path):
    # a kill between Orbax's commit and the manifest: only a failed restore can tell
    cfg = tiny_config()
    _, abstract = save_steps(tmp_path / "ck", cfg)
    (tmp_path / "ck" / "2" / ckpt.MANIFEST).unlink()
    _delete_array_file(tmp_path / "ck" / "2")
    store = ckpt.CheckpointStore(tmp_path / "ck")
    restored = store.restore_latest(abstract, cfg)
    assert restored.step == 1
    assert any("restore failed" in r or "unreadable" in r for r in store.reports), store.reports


def test_interrupted_save_tmp_dir_is_ignored(tmp_path):
    cfg = tiny_config()
    _, abstract = save_steps(tmp_path / "ck", cfg, steps=(1,))
    tmp = tmp_path / "ck" / "2.orbax-checkpoint-tmp-1234"
    shutil.copytree(tmp_path / "ck" / "1", tmp)  # what a kill mid-save leaves
    store = ckpt.CheckpointStore(tmp_path / "ck")
    assert any("incomplete checkpoint 2.orbax-checkpoint-tmp" in r for r in store.reports)
    assert store.restore_latest(abstract, cfg).step == 1


def test_load_inference_checkpoint_skips_a_damaged_step(tmp_path):
    cfg = tiny_config()
    states, _ = save_steps(tmp_path / "checkpoints", cfg)
    _truncate_largest(tmp_path / "checkpoints" / "2")
    _, params, *_ = ckpt.load_inference_checkpoint(tmp_path)
    assert_trees_equal(params, states[1].params)
    assert (tmp_path / "checkpoints" / "2").is_dir()  # inference never moves files


def test_config_mismatch_raises_naming_the_key(tmp_path):
    cfg = tiny_config()
    save_steps(tmp_path / "ck", cfg)
    other = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, width=64))
    _, abstract = make_state(other)
    with pytest.raises(ckpt.CheckpointMismatchError, match=r"model\.width: checkpoint 128, "
                                                           r"config 64"):
        ckpt.CheckpointStore(tmp_path / "ck").restore_latest(abstract, other)


def test_shape_mismatch_raises_naming_key_and_shapes(tmp_path):
    cfg = tiny_config()
    save_steps(tmp_path / "ck", cfg)
    _, abstract = make_state(dataclasses.replace(cfg, model=DiTConfig(
        width=64, depth=1, heads=4, window=cfg.model.window)))
    with pytest.raises(ckpt.CheckpointMismatchError) as err:  # config=None: shapes only
        ckpt.CheckpointStore(tmp_path / "ck").restore_latest(abstract)
    msg = str(err.value)
    # names the item / key path and both shapes, e.g. "params/ema_params/adaln/kernel:
    # checkpoint shape (128, 1, 6, 128) float32, model shape (64, 1, 6, 64) float32"
    assert re.search(r"params/(ema_)?params/[\w/]+: checkpoint shape \(128, .*model shape \(64",
                     msg), msg


def test_train_and_evaluate_refuses_a_workdir_of_another_model(tmp_path):
    save_steps(tmp_path / "checkpoints", tiny_config(num_steps=1), steps=(1,))
    other = tiny_config(num_steps=2)
    other = dataclasses.replace(other, model=dataclasses.replace(other.model, depth=2))
    with pytest.raises(ckpt.CheckpointMismatchError, match=r"model\.depth"):
        train.train_and_evaluate(other, tmp_path, splits=SPLITS)


# ---------------------------------------------------------------------------------------------
# SIGKILL at a random moment of a training run (saves every step, so often during a save)

KILL_SCRIPT = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    from bodiff_jax.training import train
    from test_train import SPLITS, tiny_config
    train.train_and_evaluate(tiny_config(num_steps=100_000, ckpt_every=1, log_every=1),
                             sys.argv[1], splits=SPLITS)
""")


def test_sigkill_during_training_then_resume_matches_uninterrupted(tmp_path):
    work = tmp_path / "killed"
    log = open(tmp_path / "child.log", "w")  # noqa: SIM115 - a file, not a pipe, that can fill
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT.format(tests=str(TESTS_DIR)),
                             str(work)], cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            steps = [p for p in (work / "checkpoints").glob("*") if p.name.isdigit()] \
                if (work / "checkpoints").is_dir() else []
            if len(steps) >= 2 or proc.poll() is not None:
                break
            time.sleep(0.05)
        assert proc.poll() is None, (tmp_path / "child.log").read_text()[-3000:]
        time.sleep(seeding.rng(2).uniform(0.0, 0.3))  # anywhere in a step or a save
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
    assert proc.returncode == -signal.SIGKILL
    last = max(int(p.name) for p in (work / "checkpoints").glob("*") if p.name.isdigit())
    target = last + 3
    resumed = train.train_and_evaluate(tiny_config(num_steps=target, ckpt_every=1,
                                                   log_every=1), work, splits=SPLITS)
    straight = train.train_and_evaluate(tiny_config(num_steps=target, ckpt_every=0),
                                        tmp_path / "straight", splits=SPLITS)
    assert int(resumed.step) == target
    assert_trees_equal(resumed, straight)
    leftovers = [p.name for p in (work / "checkpoints").iterdir() if not p.name.isdigit()]
    assert leftovers == [], leftovers  # interrupted saves were cleaned away

