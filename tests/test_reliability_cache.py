"""A read-only cache: the FID extractor is used uncached with a message,
and `train` / `evaluate` without --data give one-line errors (rc 2), never tracebacks."""

from __future__ import annotations

import numpy as np
import pytest

from bodiff_jax import cli
from bodiff_jax.evaluation import fid
from bodiff_jax.io import fileio
from bodiff_jax.evaluation import evaluate as E
from bodiff_jax.data import prepare
from bodiff_jax.data.synthetic import motion_set as synthetic
from bodiff_jax.errors import UserError
from tests.test_amass import amass_file


def _read_only(*args, **kwargs):
    raise PermissionError(13, "Permission denied", "/ro-cache/x")


def test_fid_extractor_on_a_read_only_cache_is_used_uncached(tmp_path, monkeypatch, capsys):
    root = tmp_path / "amass"
    for i in range(2):
        amass_file(root / f"CMU/s{i}_poses.npz", 60, 60, seed=i)
    out = tmp_path / "out"
    prepare.prepare_dataset(root, "default", out, progress=False,
                            splits={"train": ["CMU/s0_poses.npz", "CMU/s1_poses.npz"]})
    monkeypatch.setattr(fileio, "write_npz", _read_only)
    params, path = E.fid_extractor_for(out, steps=2, max_windows=16, stride=20,
                                       cache=tmp_path / "cache", progress=False)
    assert not path.exists()
    assert "cannot cache the extractor" in capsys.readouterr().err
    feats = fid.extract(params, np.zeros((3, 41, 22, 3), np.float32))
    assert feats.shape[0] == 3 and np.all(np.isfinite(feats))


def test_synthetic_default_on_a_read_only_cache_is_a_user_error(monkeypatch):
    monkeypatch.setattr(synthetic, "ensure_default_set", _read_only)
    with pytest.raises(UserError, match="/ro-cache/x.*BODIFF_CACHE"):
        prepare.prepare_synthetic_default(progress=False)


@pytest.mark.parametrize("cmd", [["train", "--config", "tiny", "--workdir", "{tmp}/w"],
                                 ["evaluate", "--checkpoint", "{tmp}/w", "--quiet"]])
def test_train_and_evaluate_without_data_on_a_read_only_cache(cmd, tmp_path, monkeypatch,
                                                              capsys):
    monkeypatch.setattr(synthetic, "ensure_default_set", _read_only)
    if cmd[0] == "evaluate":  # a checkpoint to evaluate
        from test_checkpoint import save_steps
        from test_train import tiny_config

        save_steps(tmp_path / "w" / "checkpoints", tiny_config(), steps=(1,))
    rc = cli.main([a.format(tmp=tmp_path) for a in cmd])
    err = capsys.readouterr().err
    assert rc == 2 and "BODIFF_CACHE" in err and "Traceback" not in err, err
