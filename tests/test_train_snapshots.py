"""train.snapshot_at_s: snapshots of the training state at training-time marks (the learning
curves' input). Tiny model and in-memory data of test_train (one compiled step for both files).
"""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
from test_train import SPLITS, assert_trees_equal, tiny_config

from bodiff_jax.training import checkpoint as ckpt_lib
from bodiff_jax import config as config_lib
from bodiff_jax.training import train, train_clock
from bodiff_jax.config import TrainConfig


def _snapshot(workdir, mark):
    path = workdir / "snapshots" / train_clock.snapshot_name(mark)
    return path, json.loads((path / "snapshot.json").read_text())


def test_snapshots_at_the_marks_of_a_budgeted_run(tmp_path):
    marks = (0.5, 1.5, 3.0)
    cfg = tiny_config(num_steps=100_000, time_budget_s=3.0, ckpt_every=0, keep_checkpoints=1,
                      log_every=5, val_batches=0, lr_schedule="cosine", snapshot_at_s=marks)
    state = train.train_and_evaluate(cfg, tmp_path, splits=SPLITS)
    final_step = int(state.step)
    metas = []
    for mark in marks:
        path, meta = _snapshot(tmp_path, mark)
        metas.append(meta)
        assert meta["mark_s"] == mark
        ck = ckpt_lib.load_inference_checkpoint(path)
        assert ck.step == meta["step"]
        assert ck.config == cfg
        assert 0.0 <= meta["lr"] <= cfg.train.lr * (1 + 1e-6)  # the float32 schedule
    reached = [m for m in metas if m["reached"]]
    # the marks passed come first, each at or after its mark; the budget's schedule can end
    # before the last marks (it ends ~2% early, more when the first steps were slow): those
    # hold the final state
    assert metas[: len(reached)] == reached and reached, metas
    assert all(m["train_s"] >= m["mark_s"] for m in reached)
    assert all(m["step"] == final_step for m in metas[len(reached):])
    steps = [m["step"] for m in reached] + ([final_step] if len(reached) < len(marks) else [])
    assert steps == sorted(set(steps)), steps  # strictly increasing
    assert [m["train_s"] for m in metas] == sorted(m["train_s"] for m in metas)
    # the last snapshot is the final state; the checkpoints' pruning (keep 1) left every
    # snapshot
    last = ckpt_lib.load_inference_checkpoint(tmp_path / "snapshots" / "3s")
    assert last.step == final_step
    assert_trees_equal(last.ema_params, state.ema_params)
    if not metas[-1]["reached"]:  # the schedule ran to its end: the cosine is near 0
        assert metas[-1]["lr"] < 0.05 * cfg.train.lr
    assert not list((tmp_path / "snapshots").glob(".*"))  # no scratch folder left


def test_a_resumed_run_keeps_the_marks_it_has_passed(tmp_path):
    cfg = tiny_config(num_steps=12, ckpt_every=0, val_batches=0, snapshot_at_s=(1e-3, 1e6))
    train.train_and_evaluate(cfg, tmp_path, splits=SPLITS)
    early, meta_early = _snapshot(tmp_path, 1e-3)
    _, meta_late = _snapshot(tmp_path, 1e6)
    assert meta_early["reached"] and 1 <= meta_early["step"] < 12
    assert not meta_late["reached"] and meta_late["step"] == 12  # saved at the run's end
    before = (early / "snapshot.json").read_bytes()

    longer = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, num_steps=20))
    train.train_and_evaluate(longer, tmp_path, splits=SPLITS)
    assert (early / "snapshot.json").read_bytes() == before  # passed before the resume: kept
    _, meta_late = _snapshot(tmp_path, 1e6)
    assert meta_late["step"] == 20 and meta_late["run_started_at_step"] == 12  # re-saved
    assert ckpt_lib.load_inference_checkpoint(tmp_path / "snapshots" / "1e+06s").step == 20


@pytest.mark.parametrize("marks, budget, words", [
    ((-1.0,), None, "positive"),
    ((0.0, 1.0), None, "positive"),
    ((math.nan,), None, "positive"),
    ((5.0, 2.0), None, "increasing"),
    ((2.0, 2.0), None, "increasing"),
    ((10.0, 100.0), 60.0, "past train.time_budget_s"),
])
def test_bad_marks_are_clear_errors(marks, budget, words):
    with pytest.raises(ValueError, match="train.snapshot_at_s") as err:
        TrainConfig(snapshot_at_s=marks, time_budget_s=budget)
    assert words in str(err.value)


def test_marks_round_trip_and_parse_from_the_command_line():
    cfg = tiny_config(time_budget_s=20.0, snapshot_at_s=(2.0, 4.5, 20.0))
    assert config_lib.from_dict(json.loads(json.dumps(config_lib.to_dict(cfg)))) == cfg
    tp = config_lib.field_types(TrainConfig)["snapshot_at_s"]
    assert config_lib.parse_value("60,150,300", tp) == (60.0, 150.0, 300.0)
    assert TrainConfig().snapshot_at_s == ()
