"""`--checkpoint` with official weights (a fabricated file in the official state-dict layout),
the one resolver behind sample / evaluate / stream, and the exit codes of user errors."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

from bodiff_jax import cli
from bodiff_jax.io import convert
from bodiff_jax.commands import _common as C
from bodiff_jax.commands import fk as fk_cmd
from bodiff_jax.commands import sample as sample_cmd
from bodiff_jax.commands.signal import Y_UP_TO_Z_UP, rotate_signal
from bodiff_jax.diffusion.schedule import DiffusionConfig
from bodiff_jax.errors import UserError
from bodiff_jax.models import DiTConfig

# The official layout at a small width: heads = width / 64 as the loader infers it.
SMALL = dataclasses.replace(DiTConfig.tiny(), width=64, heads=1)


def _state_dict(config: DiTConfig, seed: int = 0) -> dict[str, np.ndarray]:
    """Random tensors under the official names and shapes (pos_embed: the zero buffer)."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, shape in convert.official_shapes(config).items():
        if name == "pos_embed":
            out[name] = np.zeros(shape, np.float32)
        else:
            bound = 1.0 / np.sqrt(shape[-1])
            out[name] = rng.uniform(-bound, bound, shape).astype(np.float32)
    return out


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    folder = tmp_path_factory.mktemp("weights")
    state = _state_dict(SMALL)
    np.savez(folder / "small.npz", **state)
    return folder / "small.npz", state


@pytest.fixture(scope="module")
def signal(tmp_path_factory):
    """A (T, 54) Z-up signal of the procedural motion (`bodiff fk --out`)."""
    path = tmp_path_factory.mktemp("sig") / "walk.npy"
    assert fk_cmd.main(["--frames", "61", "--out", str(path)]) == 0
    return path


def _leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_resolver_reads_official_npz_and_pt(weights, tmp_path):
    import torch  # .pt files; in the test extra
    path, state = weights
    model = C.resolve_model(path)
    assert model.kind == "official" and model.source == path
    assert model.config.model == SMALL
    assert model.config.diffusion == DiffusionConfig(predict="eps")  # the official process
    expected, _ = convert.load_official_weights(state)
    _leaves_equal(model.params, expected)
    pt = tmp_path / "ema_0.9999_600000.pt"
    torch.save({k: torch.from_numpy(v) for k, v in state.items()}, pt)
    _leaves_equal(C.resolve_model(pt).params, expected)


def test_resolver_reads_the_official_size(tmp_path):
    state = _state_dict(DiTConfig.official())
    np.savez(tmp_path / "official.npz", **state)
    model = C.resolve_model(tmp_path / "official.npz")
    assert model.config.model == DiTConfig.official()
    assert model.config.diffusion.predict == "eps" and model.config.data.window == 41


@pytest.mark.parametrize("case, message", [
    ("missing", "no such file or directory"),
    ("not_weights", "not weights"),
    ("garbage", "cannot be read"),
    ("missing_tensor", "out.featsFinal.weight"),
    ("empty_dir", "no committed checkpoint step"),
])
def test_resolver_errors_are_user_errors(weights, tmp_path, case, message):
    path = tmp_path / case
    if case == "not_weights":
        path = tmp_path / "x.json"
        path.write_text("{}")
    elif case == "garbage":
        path = tmp_path / "g.npz"
        path.write_bytes(b"not a zip file at all")
    elif case == "missing_tensor":
        state = dict(weights[1])
        del state["out.featsFinal.weight"]
        path = tmp_path / "m.npz"
        np.savez(path, **state)
    elif case == "empty_dir":
        path.mkdir()
    with pytest.raises(UserError, match=message):
        C.resolve_model(path)


def test_sample_with_official_weights_is_the_official_sampler(weights, signal, tmp_path,
                                                              capsys):
    from bodiff_jax.evaluation import evaluate as E

    path, state = weights
    out = tmp_path / "pred.npz"
    assert sample_cmd.main(["--checkpoint", str(path), "--input", str(signal), "--out",
                            str(out), "--steps", "3"]) == 0
    err = capsys.readouterr().err
    assert "official weights" in err and "Z-up as the training data" in err
    assert "sampler official" in err
    # the same as the Python API with the official test script's settings
    params, _ = convert.load_official_weights(state)
    sparse = np.load(signal)
    ref = E.predict_sequence(params, convert.official_experiment(SMALL), sparse,
                             jax.random.key(0), steps=3, stride=20, sampler="official")
    with np.load(out) as z:
        np.testing.assert_allclose(z["rot6d"], np.asarray(ref), atol=1e-5)
        assert z["positions"].shape == (len(sparse), 22, 3)

    # a Y-up copy of the signal is detected, turned to Z-up, and gives the same motion
    yup = tmp_path / "walk_yup.npy"
    np.save(yup, rotate_signal(sparse, Y_UP_TO_Z_UP.T))
    out2 = tmp_path / "pred2.npz"
    assert sample_cmd.main(["--checkpoint", str(path), "--input", str(yup), "--out",
                            str(out2), "--steps", "3"]) == 0
    assert "looks Y-up" in capsys.readouterr().err
    with np.load(out) as a, np.load(out2) as b:
        np.testing.assert_allclose(a["positions"], b["positions"], atol=1e-4)


def _run(argv, capsys):
    rc = cli.main(argv)
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("extra, message", [
    (["--steps", "0"], "--steps must be >= 1"),
    (["--out", "/proc/pred.npz"], "cannot create files in /proc"),
    (["--gif", "a.avi"], ".gif or .mp4"),
    (["--input", "/no/such.npy"], "no such file"),
    (["--checkpoint", "/no/such/run"], "no such file or directory"),
])
def test_sample_user_errors_exit_2_with_one_line(weights, signal, tmp_path, capsys, extra,
                                                 message, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = ["sample", "--checkpoint", str(weights[0]), "--input", str(signal), *extra]
    rc, err = _run(argv, capsys)
    assert rc == 2, err
    assert message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    assert not list(tmp_path.glob("*_pred.npz"))  # refused before sampling


def test_mp4_without_ffmpeg_is_refused_before_sampling(weights, signal, tmp_path, capsys,
                                                       monkeypatch):
    from bodiff_jax.io import viz

    monkeypatch.setattr(viz, "ffmpeg_path", lambda: None)
    rc, err = _run(["sample", "--checkpoint", str(weights[0]), "--input", str(signal),
                    "--out", str(tmp_path / "p.npz"), "--gif", str(tmp_path / "p.mp4")], capsys)
    assert rc == 2 and "MP4 needs ffmpeg" in err and "bodiff-jax[viz]" in err
    assert not (tmp_path / "p.npz").exists()


def test_debug_shows_the_traceback_and_internal_errors_exit_1(capsys, monkeypatch):
    with pytest.raises(UserError):
        cli.main(["sample", "--debug", "--checkpoint", "/no/such", "--input", "/no/x.npy"])

    def broken(*a, **k):
        raise RuntimeError("boom")

    monkeypatch.setattr(fk_cmd, "procedural_motion", broken)
    rc, err = _run(["fk", "--frames", "4"], capsys)
    assert rc == 1
    assert "internal error: RuntimeError: boom" in err and "--debug" in err
    assert "Traceback" not in err
    with pytest.raises(RuntimeError, match="boom"):
        cli.main(["fk", "--debug", "--frames", "4"])
    assert fk_cmd.main(["--out", "x.txt"]) == 2  # --debug does not outlive its command


def test_evaluate_and_stream_use_the_same_resolver(weights, tmp_path, capsys, monkeypatch):
    from bodiff_jax.commands import evaluate as ecmd
    from bodiff_jax.commands import stream as scmd

    seen = []
    real = C.resolve_model

    def spy(path, **kw):
        seen.append(str(path))
        return real(path, **kw)

    monkeypatch.setattr(C, "resolve_model", spy)
    # stream: 4 poses from the official-layout file
    out = tmp_path / "poses.jsonl"
    assert scmd.main(["--checkpoint", str(weights[0]), "--synthetic",
                      "--synthetic-seconds", "0.3", "--max-frames", "4", "--steps", "2",
                      "--out", str(out), "--quiet"]) == 0
    assert len(out.read_text().splitlines()) == 4
    # evaluate: a bad --data is refused before the model loads; a bad checkpoint is named
    assert ecmd.main(["--checkpoint", str(weights[0]), "--data", str(tmp_path / "no")]) == 2
    assert "no such directory" in capsys.readouterr().err
    assert ecmd.main(["--checkpoint", str(tmp_path / "none.pt"), "--quiet"]) == 2
    assert "none.pt" in capsys.readouterr().err
    assert seen == [str(weights[0]), str(tmp_path / "none.pt")]


def test_evaluate_with_official_weights_end_to_end(weights, tmp_path, monkeypatch, capsys):
    from bodiff_jax.commands import evaluate as ecmd
    from bodiff_jax.data.synthetic import motion_set as synthetic
    from bodiff_jax.data.prepare import prepare_dataset

    monkeypatch.setenv("BODIFF_CACHE", str(tmp_path / "cache"))
    raw = synthetic.write_synthetic_set(
        tmp_path / "raw", num_train=1, num_test=1, seed=0,
        config=synthetic.SyntheticConfig(min_seconds=1.2, max_seconds=1.4))
    prepare_dataset(raw, "default", tmp_path / "prep", progress=False)
    monkeypatch.chdir(tmp_path)
    assert ecmd.main(["--checkpoint", str(weights[0]), "--data", str(tmp_path / "prep"),
                      "--no-fid", "--steps", "2", "--max-frames", "60", "--quiet"]) == 0
    out = tmp_path / "eval_small_test"  # beside the user, not beside the weights
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["checkpoint"] == str(weights[0])
    assert metrics["config"]["diffusion"]["predict"] == "eps"  # sampled as officially trained
    assert "MPJPE" in capsys.readouterr().out
