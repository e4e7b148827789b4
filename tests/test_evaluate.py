"""The evaluation pipeline: a perfect predictor scores zero, placement is FK + head alignment,
a tiny trained checkpoint evaluates and samples through the commands, bad inputs are named.

Tiny everywhere: a 3 + 2 sequence synthetic set of ~2 s, the experiments' --tiny-test model
and training config (so the compiled train step and sampler are shared with test_demo.py and
test_experiments.py when they run in the same process), 2 sampling steps, 60-frame clips.
"""

import dataclasses
import json

import jax
import numpy as np
import pytest

from bodiff_jax.evaluation import evaluate as E
from bodiff_jax.evaluation import fid
from bodiff_jax.geometry import kinematics, skeleton
from bodiff_jax.inference import smoothing
from bodiff_jax.data.synthetic import motion_set as synthetic
from bodiff_jax.data.prepare import prepare_dataset
from bodiff_jax.data.splits import open_split
from bodiff_jax.evaluation.eval_report import EvalResult, write_results
from bodiff_jax.inference.sequence import default_stride, predict_sequence
from bodiff_jax.evaluation.metrics import METRIC_KEYS
from bodiff_jax.inference.placement import place_prediction

TINY = E.EvalOptions(steps=2, max_sequences=1, max_frames=60, fid=False)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(autouse=True)
def _env(cache, monkeypatch):
    monkeypatch.setenv("BODIFF_CACHE", str(cache))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    raw = synthetic.write_synthetic_set(
        root / "raw", num_train=3, num_test=2, seed=0,
        config=synthetic.SyntheticConfig(min_seconds=1.6, max_seconds=2.0))
    prepare_dataset(raw, "default", root / "prep", progress=False)
    return root / "prep"


@pytest.fixture(scope="module")
def checkpoint(data, tmp_path_factory, cache):
    from bodiff_jax import runs
    from bodiff_jax.configs import recipes

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("BODIFF_CACHE", str(cache))
        cfg = recipes.experiment_config(recipes.bodiffusion_model(tiny_test=True), name="t",
                                       data_root=data, budget_s=None, tiny_test=True)
        workdir = tmp_path_factory.mktemp("run") / "bodiffusion"
        runs.train_or_load(cfg, workdir, progress=False)
    return workdir


def test_perfect_prediction_scores_zero(data):
    test = open_split(data, "test")
    seqs = [test.sequence(i) for i in range(len(test))]
    windows = fid.windows_from_sequences([s["positions"] for s in seqs], 41, 10)
    # an untrained extractor is enough: identical window sets give identical features
    extractor = fid.init_extractor(jax.random.key(0), fid.ExtractorConfig(window=41))
    options = E.EvalOptions()
    result = E.evaluate_split(lambda seq, key: seq["x0"], test, method="oracle",
                              options=options, fid_extractor=extractor, progress=False,
                              keep_predictions=True)
    o = result.overall
    assert o["num_sequences"] == len(test) and len(result.per_sequence) == len(test)
    # float32 FK of metre-scale bodies: ~1e-6 m = 1e-4 cm per joint
    for key in ("mpjpe_cm", "hand_pe_cm", "upper_pe_cm", "lower_pe_cm", "root_pe_cm"):
        assert o[key] < 1e-3, key
    # float32 6D -> axis-angle round trip of the same rotations: ~1e-5 deg
    assert o["mpjre_deg"] < 1e-3 and o["geodesic_deg"] < 1e-3
    # velocity differences of 1e-6 m position noise times 60 fps: ~1e-4 cm/s
    assert o["mpjve_cm_s"] < 1e-2
    # the jerk (x fps^3 = 2.16e5) amplifies float32 noise: 1% of the ground truth's jitter
    assert o["jitter_km_s3"] == pytest.approx(o["gt_jitter_km_s3"], rel=1e-2)
    # identical window sets: the two Gaussians coincide up to eigen round-off
    assert o["fid"] == pytest.approx(0.0, abs=1e-6)
    assert windows.shape[0] == result.info["fid_windows"]
    name = seqs[0]["name"]
    np.testing.assert_allclose(result.predictions[name]["positions"], seqs[0]["positions"],
                               atol=1e-4)  # metres; float32 FK at up to a few metres


def test_place_prediction_is_fk_then_head_alignment(data):
    seq = open_split(data, "test").sequence(0)
    sparse = np.array(seq["sparse"][:50])
    sparse[:, 36:39] += np.array([1.0, -2.0, 0.5], np.float32)  # move the tracked head
    placed = place_prediction(seq["x0"][:50], sparse)
    offsets = skeleton.default_rest_offsets()
    # head joint exactly on the tracked head (float32 subtraction then addition: ~1e-6 m)
    np.testing.assert_allclose(placed["positions"][:, 15], sparse[:, 36:39], atol=1e-5)
    # the body is the GT body shifted by the same offset (rigid translation; 1e-4 m float32)
    np.testing.assert_allclose(placed["positions"],
                               seq["positions"][:50] + np.array([1.0, -2.0, 0.5]), atol=1e-4)
    # trans reproduces the positions through FK with root translation (float32: 1e-5 m)
    _, pos = kinematics.forward_kinematics(placed["local_rotmats"], offsets,
                                           root_translation=placed["trans"])
    np.testing.assert_allclose(np.asarray(pos), placed["positions"], atol=1e-5)
    with pytest.raises(ValueError, match=r"\(50, 54\)"):
        place_prediction(seq["x0"][:50], sparse[:40])


def test_predict_sequence_dispatches_on_the_model():
    from bodiff_jax import models
    from bodiff_jax.configs import recipes

    sparse = np.asarray(jax.random.normal(jax.random.key(1), (60, 54)), np.float32) * 0.1
    ap = recipes.avatarposer_model(tiny_test=True)
    out = predict_sequence(models.init_params(jax.random.key(0), ap), ap, sparse,
                             jax.random.key(2))
    assert out.shape == (60, 22, 6) and not models.is_denoiser(ap)
    assert models.display_name(ap) == "AvatarPoser (single frame)"
    dit = recipes.bodiffusion_model(tiny_test=True)
    out = predict_sequence(models.init_params(jax.random.key(0), dit), dit, sparse,
                             jax.random.key(2), steps=2)
    assert out.shape == (60, 22, 6) and models.is_denoiser(dit)
    assert default_stride(41) == 20 and default_stride(1) == 1


def test_evaluate_checkpoint_writes_metrics(checkpoint, data, tmp_path):
    from bodiff_jax.commands import evaluate as cmd

    out = tmp_path / "eval"
    rc = cmd.main(["--checkpoint", str(checkpoint), "--data", str(data), "--out", str(out),
                   "--steps", "2", "--max-sequences", "1", "--max-frames", "60",
                   "--fid-steps", "2", "--quiet"])
    assert rc == 0
    payload = json.loads((out / "metrics.json").read_text())
    overall = payload["overall"]
    assert overall["num_sequences"] == 1 and np.isfinite(overall["mpjpe_cm"])
    assert "fid" in overall and payload["fid_name"] == fid.FID_NAME
    seq = payload["methods"]["BoDiffusion"]["per_sequence"][0]
    assert seq["frames"] == 60
    md = (out / "metrics.md").read_text()
    assert "MPJPE [cm]" in md and "Per sequence" in md and "| 60 |" in md
    # the extractor was cached and is reused by a second evaluation
    cached = list((E.cache_dir() / "fid").glob("extractor_*.npz"))
    assert len(cached) == 1
    result = E.evaluate_checkpoint(checkpoint, data, options=E.EvalOptions(
        steps=2, max_sequences=1, max_frames=60, fid_steps=2, fit_trackers=True,
        smooth_sigma=smoothing.DEFAULT_SIGMA), out_dir=tmp_path / "e2", progress=False)
    # same extractor; the command smooths and fits the trackers by default for a model
    # trained here
    assert result.overall["fid"] == pytest.approx(overall["fid"], rel=1e-5)


def test_sample_command_amass_file_and_sparse_array(checkpoint, data, tmp_path, capsys):
    from bodiff_jax.commands import sample as cmd

    amass = next((data.parent / "raw" / "SYNTH" / "test").glob("*.npz"))
    out = tmp_path / "pred.npz"
    rc = cmd.main(["--checkpoint", str(checkpoint), "--input", str(amass), "--out", str(out),
                   "--steps", "2", "--max-frames", "60", "--bvh", str(tmp_path / "p.bvh"),
                   "--amass-npz", str(tmp_path / "p_amass.npz"), "--gif",
                   str(tmp_path / "p.gif"), "--gif-frames", "3"])
    assert rc == 0
    with np.load(out) as z:
        assert z["rot6d"].shape == (60, 22, 6) and z["positions"].shape == (60, 22, 3)
        assert z["local_rotmats"].shape == (60, 22, 3, 3) and z["trans"].shape == (60, 3)
        sparse = z["sparse"]
    assert "MPJPE" in capsys.readouterr().out  # metrics against the file's own motion
    assert (tmp_path / "p.bvh").read_text().startswith("HIERARCHY")
    with np.load(tmp_path / "p_amass.npz") as z:
        assert z["poses"].shape == (60, 156)
    assert (tmp_path / "p.gif").stat().st_size > 0
    # the same signal as a bare (T, 54) array gives the same prediction (same key)
    np.save(tmp_path / "sparse.npy", sparse)
    rc = cmd.main(["--checkpoint", str(checkpoint), "--input", str(tmp_path / "sparse.npy"),
                   "--out", str(tmp_path / "pred2.npz"), "--steps", "2"])
    assert rc == 0
    with np.load(out) as a, np.load(tmp_path / "pred2.npz") as b:
        np.testing.assert_allclose(a["positions"], b["positions"], atol=1e-5)  # same program


def test_bad_inputs_are_named(checkpoint, tmp_path, capsys):
    from bodiff_jax.commands import evaluate as ecmd
    from bodiff_jax.commands import sample as scmd

    np.save(tmp_path / "bad.npy", np.zeros((10, 53), np.float32))
    assert scmd.main(["--checkpoint", str(checkpoint), "--input",
                      str(tmp_path / "bad.npy")]) == 2
    err = capsys.readouterr().err
    assert "bad.npy" in err and "(T >= 1, 54)" in err and "(10, 53)" in err
    assert ecmd.main(["--checkpoint", str(tmp_path / "nothing"), "--quiet"]) == 2
    assert "nothing" in capsys.readouterr().err
    with pytest.raises(ValueError, match="max_frames"):
        E.EvalOptions(max_frames=2)


def test_bench_lists_and_rejects_unknown(capsys):
    from bodiff_jax.commands import bench

    assert bench.main(["--list"]) == 0
    assert "sampler" in capsys.readouterr().out
    assert bench.main(["no_such_benchmark"]) == 2
    assert "unknown benchmark" in capsys.readouterr().err


def test_results_markdown_and_atomic_json(tmp_path):
    rows = [{"name": "a", "frames": 10, **{k: 1.0 for k in E.METRIC_KEYS}}]
    result = EvalResult(method="m", per_sequence=rows,
                          overall={**{k: 1.0 for k in E.METRIC_KEYS}, "num_sequences": 1})
    js, md = write_results(tmp_path, [result], meta={"x": np.float32(2.0)})
    assert json.loads(js.read_text())["x"] == 2.0
    text = md.read_text()
    assert "| a | 10 |" in text and "Jitter [km/s^3]" in text
    assert not list(tmp_path.glob(".*.tmp"))  # no temporaries left


class _CroppedSplit:
    """The test split's sequences cut to several lengths (one shorter than a window)."""

    def __init__(self, split, lengths):
        self.split, self.lengths = split, lengths

    def __len__(self):
        return len(self.lengths)

    def sequence(self, i):
        raw = self.split.sequence(i % len(self.split))
        n = self.lengths[i]
        return {**{k: v[:n] for k, v in raw.items() if hasattr(v, "shape")},
                "name": f"cut_{i}_{n}"}


def test_batched_evaluation_matches_the_per_sequence_path(checkpoint, data):
    # the tiny trained model with smoothing, five lengths in 2 batches. The tracker fit is
    # compared on realistic poses in test_batch_inference: this barely trained model's
    # rotations are far from any body (MPJRE ~70 deg) and its Gauss-Newton solves amplify
    # float32 rounding to 0.1 deg, while on a trained model's (benchmarks/evaluate_speed.py,
    # the synthetic test split) the overall metrics with the fit agree to 3e-7.
    params, cfg, _ = E.load_model(checkpoint)
    split = _CroppedSplit(open_split(data, "test"), [30, 89, 96, 61, 90])
    base = E.EvalOptions(steps=2, fid=False, smooth_sigma=1.0, batch_sequences=3)
    results = [E.evaluate_split(E.make_predictor(params, cfg, opts), split, options=opts,
                                progress=False)
               for opts in (dataclasses.replace(base, batched=False), base)]
    one, many = results
    assert [r["frames"] for r in many.per_sequence] == split.lengths
    # the same noise and windows: only float32 rounding of GEMMs of other batch sizes differs
    # (poses within ~1e-7), far below 1e-6 cm / deg
    for a, b in zip(one.per_sequence, many.per_sequence, strict=True):
        assert a["name"] == b["name"]
        for k in METRIC_KEYS:
            assert abs(a[k] - b[k]) <= 1e-6 * max(1.0, abs(a[k])), (a["name"], k)
    for k in METRIC_KEYS:
        assert abs(one.overall[k] - many.overall[k]) <= 1e-6 * max(1.0, abs(one.overall[k])), k


def test_fewest_steps_within_the_tolerance_of_fifty():
    from bodiff_jax.evaluation.sampling_steps import fewest_steps

    curve = {5: {"mpjpe_cm": 4.48}, 10: {"mpjpe_cm": 4.53}, 20: {"mpjpe_cm": 4.59},
             50: {"mpjpe_cm": 4.68}}
    assert fewest_steps(curve) == 5  # fewer steps may be more accurate
    curve = {5: {"mpjpe_cm": 4.80}, 10: {"mpjpe_cm": 4.72}, 20: {"mpjpe_cm": 4.70},
             50: {"mpjpe_cm": 4.68}}
    assert fewest_steps(curve) == 10  # 4.72 <= 4.68 + 0.05 < 4.80
    with pytest.raises(ValueError, match="50-step"):
        fewest_steps({5: {"mpjpe_cm": 1.0}})


def test_measured_default_steps_are_recorded_and_used(checkpoint, data, tmp_path):
    from bodiff_jax.training import checkpoint as ckpt_lib
    from bodiff_jax.evaluation import sampling_steps as S
    from bodiff_jax.commands import evaluate as cmd

    opts = E.EvalOptions(max_sequences=1, max_frames=60, fid=False)
    record = S.measure_default_steps(checkpoint, data, steps=(2, 3), options=opts)
    assert sorted(record["curve"]) == ["2", "3", "50"]
    assert record["default_steps"] == S.fewest_steps({int(k): v for k, v in
                                                      record["curve"].items()})
    step_dir = ckpt_lib.find_checkpoint_dir(checkpoint)
    assert S.default_steps_for(step_dir) == record["default_steps"]
    assert ckpt_lib.verify_step_dir(step_dir)  # the manifest still vouches for the step
    out = tmp_path / "eval"
    assert cmd.main(["--checkpoint", str(checkpoint), "--data", str(data), "--out", str(out),
                     "--max-sequences", "1", "--max-frames", "60", "--no-fid",
                     "--quiet"]) == 0
    meta = json.loads((out / "metrics.json").read_text())
    assert meta["options"]["steps"] == record["default_steps"]
    (step_dir / ckpt_lib.SAMPLING_STEPS).unlink()  # other tests keep the 50-step default
    assert S.default_steps_for(step_dir) == 50
    assert S.default_steps_for("weights.pt", "official") == 50


def test_sample_command_on_a_folder(checkpoint, data, tmp_path):
    from bodiff_jax.commands import sample as cmd

    test = open_split(data, "test")
    folder = tmp_path / "takes"
    folder.mkdir()
    lengths = [50, 70]
    for i, n in enumerate(lengths):
        np.save(folder / f"take{i}.npy", test.sequence(i % len(test))["sparse"][:n])
    out = tmp_path / "pred"
    assert cmd.main(["--checkpoint", str(checkpoint), "--input", str(folder), "--out",
                     str(out), "--steps", "2", "--up", "z", "--quiet"]) == 0
    for i, n in enumerate(lengths):
        with np.load(out / f"take{i}_pred.npz") as z:
            assert z["positions"].shape == (n, 22, 3) and np.isfinite(z["positions"]).all()
