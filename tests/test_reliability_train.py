"""Reliability of checkpoints and training: a step is loaded only when verified, a
diverging resume stops without rotating verified steps out, metrics.jsonl holds each step once,
no silent restart at step 0, a mismatched resume is refused before config.json is written, one
run per workdir, and inference names the step it loaded."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_checkpoint import _truncate_largest, make_state, save_steps
from test_train import SPLITS, assert_trees_equal, read_jsonl, tiny_config

from bodiff_jax.training import checkpoint as ckpt
from bodiff_jax import cli
from bodiff_jax.io import fileio
from bodiff_jax.training import train
from bodiff_jax.errors import UserError


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _save_without_manifest(directory: Path, config, step: int, change) -> None:
    """A step killed between Orbax's commit and the manifest, holding `change(params)`."""
    state, _ = make_state(config, seed=step)
    state = state._replace(step=np.int32(step), params=change(state.params))
    store = ckpt.CheckpointStore(directory, keep=5)
    store.save(step, state, config, {"seed": 0})
    store.close()
    (directory / str(step) / ckpt.MANIFEST).unlink()


# ----------------------------------------------------------------------------- finding 4


@pytest.mark.parametrize("bad", [np.nan, 1.29e38])
def test_a_step_without_manifest_and_implausible_values_is_not_loaded(tmp_path, bad):
    cfg = tiny_config()
    states, abstract = save_steps(tmp_path / "ck", cfg, steps=(1,))

    def damage(params):
        leaves, tree = jax.tree.flatten(params)
        leaves[0] = leaves[0].at[(0,) * leaves[0].ndim].set(bad)
        return jax.tree.unflatten(tree, leaves)

    _save_without_manifest(tmp_path / "ck", cfg, 2, damage)
    store = ckpt.CheckpointStore(tmp_path / "ck")
    restored = store.restore_latest(abstract, cfg)
    assert restored.step == 1
    assert_trees_equal(restored.state, states[1])
    assert any("step 2 is damaged" in r for r in store.reports), store.reports
    with pytest.raises(ckpt.CorruptCheckpointError):
        ckpt.restore_step_dir(tmp_path / "ck.corrupt" / next(
            p.name for p in (tmp_path / "ck.corrupt").iterdir()), abstract)


def test_an_intact_step_without_manifest_is_loaded_and_said_so(tmp_path, capsys):
    cfg = tiny_config()
    save_steps(tmp_path / "ck", cfg, steps=(1,))
    _save_without_manifest(tmp_path / "ck", cfg, 2, lambda p: p)
    _, abstract = make_state(cfg)
    restored = ckpt.CheckpointStore(tmp_path / "ck").restore_latest(abstract, cfg)
    assert restored.step == 2
    assert "no manifest" in capsys.readouterr().err


def test_a_diverging_resume_stops_and_keeps_the_verified_steps(tmp_path):
    work = tmp_path / "w"
    train.train_and_evaluate(tiny_config(num_steps=2, ckpt_every=1, log_every=1), work,
                             splits=SPLITS)
    before = _snapshot(work / "checkpoints")

    def nan_loss(params, key, batch):
        loss = sum(jnp.sum(x) for x in jax.tree.leaves(params)) * jnp.nan
        return loss, {}

    for log_every in (1, 100):  # caught at the log, or at the save when nothing was logged
        with pytest.raises(train.TrainingDivergedError, match="resuming from step 2"):
            train.train_and_evaluate(tiny_config(num_steps=8, ckpt_every=1, log_every=log_every),
                                     work, splits=SPLITS, loss_fn=nan_loss)
        assert _snapshot(work / "checkpoints") == before


# ----------------------------------------------------------------------------- finding 6


def test_an_unreadable_file_is_a_user_error_and_the_step_stays(tmp_path, monkeypatch):
    cfg = tiny_config()
    _, abstract = save_steps(tmp_path / "ck", cfg)
    victim = next(p for p in sorted((tmp_path / "ck" / "2" / "params").rglob("*")) if p.is_file())
    real_open = os.open

    def denied(path, *args, **kwargs):
        if Path(path) == victim:
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(ckpt.os, "open", denied)
    with pytest.raises(ckpt.CheckpointUnreadableError, match="Permission denied"):
        ckpt.CheckpointStore(tmp_path / "ck").restore_latest(abstract, cfg)
    assert (tmp_path / "ck" / "2").is_dir() and not (tmp_path / "ck.corrupt").exists()
    assert issubclass(ckpt.CheckpointUnreadableError, UserError)


# ----------------------------------------------------------------------------- finding 7


def test_metrics_jsonl_holds_each_step_once_after_a_resume(tmp_path):
    work = tmp_path / "w"
    cfg = tiny_config(num_steps=4, ckpt_every=2, log_every=1)
    train.train_and_evaluate(cfg, work, splits=SPLITS)
    shutil.rmtree(work / "checkpoints" / "4")  # as if killed after logging 3, 4
    with open(work / "metrics.jsonl", "a") as f:
        f.write('{"step": 5, "loss": 0.')  # and a torn line
    train.train_and_evaluate(cfg, work, splits=SPLITS)
    assert [r["step"] for r in read_jsonl(work / "metrics.jsonl")] == [1, 2, 3, 4]


def test_every_step_damaged_refuses_to_restart_at_zero_unless_asked(tmp_path):
    work = tmp_path / "w"
    cfg = tiny_config(num_steps=2, ckpt_every=1, log_every=1)
    train.train_and_evaluate(cfg, work, splits=SPLITS)
    for step in (1, 2):
        _truncate_largest(work / "checkpoints" / str(step))
    for _ in range(2):  # also on the run after the damaged steps were moved aside
        with pytest.raises(UserError, match="refusing to start again at step 0"):
            train.train_and_evaluate(cfg, work, splits=SPLITS)
    state = train.train_and_evaluate(cfg, work, splits=SPLITS, restart=True)
    assert int(state.step) == 2


# ----------------------------------------------------------------------------- finding 12


def test_a_mismatched_resume_is_refused_before_config_json_is_written(tmp_path):
    work = tmp_path / "w"
    train.train_and_evaluate(tiny_config(num_steps=1), work, splits=SPLITS)
    before = (work / "config.json").read_bytes()
    other = tiny_config(num_steps=2)
    other = dataclasses.replace(other, model=dataclasses.replace(other.model, depth=2))
    with pytest.raises(ckpt.CheckpointMismatchError, match=r"model\.depth"):
        train.train_and_evaluate(other, work, splits=SPLITS)
    assert (work / "config.json").read_bytes() == before


def test_cli_mismatched_resume_is_one_line_rc_2(tmp_path, capsys, monkeypatch):
    from bodiff_jax.configs import get_config

    cfg = get_config("tiny")
    other = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, depth=cfg.model.depth + 1))
    work = tmp_path / "w"
    save_steps(work / "checkpoints", other, steps=(1,))
    (work / "config.json").write_text("{}\n")
    monkeypatch.setattr(train, "_open_splits", lambda c: pytest.fail("data opened"))
    rc = cli.main(["train", "--config", "tiny", "--workdir", str(work)])
    err = capsys.readouterr().err
    assert rc == 2 and "model.depth" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert (work / "config.json").read_text() == "{}\n"


# ----------------------------------------------------------------------------- finding 11


def test_a_second_run_on_one_workdir_is_refused_naming_the_holder(tmp_path):
    work = tmp_path / "w"
    work.mkdir()
    with fileio.exclusive_lock(work / train.WORKDIR_LOCK), pytest.raises(
            UserError, match=f"process {os.getpid()}"):
        train.train_and_evaluate(tiny_config(num_steps=1), work, splits=SPLITS)
    assert not (work / "checkpoints").exists()
    (work / train.WORKDIR_LOCK).write_text(json.dumps({"pid": 2**22 + 4321}))  # a dead holder
    assert int(train.train_and_evaluate(tiny_config(num_steps=1), work, splits=SPLITS).step) == 1


# ----------------------------------------------------------------------------- finding 9


def test_inference_names_the_step_it_loaded(tmp_path):
    from bodiff_jax.evaluation import evaluate

    cfg = tiny_config()
    states, _ = save_steps(tmp_path / "checkpoints", cfg)
    _truncate_largest(tmp_path / "checkpoints" / "2")
    ck = ckpt.load_inference_checkpoint(tmp_path)
    assert ck.step == 1 and ck.step_dir.name == "1"
    assert_trees_equal(ck.params, states[1].params)
    _, _, step_dir = evaluate.load_model(tmp_path)
    assert step_dir.name == "1"
