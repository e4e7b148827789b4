"""Every experiment script runs end to end at its --tiny-test setting on a tiny synthetic set
and writes its table (table.md + results.json) into the run directory.

Kept small: a 3 + 2 sequence set of ~2 s, the --tiny-test models (2 training steps), one
60-frame test clip, 2 sampling steps; FID only in table1 (its code path); table1 with two of
its four methods (the two test_demo.py trains too: one compile in one process), table2 with
two of its four windows, ddim_steps with one step count (the other values change numbers,
not code paths).
"""

import json

import pytest

from bodiff_jax.data.synthetic import motion_set as synthetic
from bodiff_jax.data.prepare import prepare_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    raw = synthetic.write_synthetic_set(
        root / "raw", num_train=3, num_test=2, seed=0,
        config=synthetic.SyntheticConfig(min_seconds=1.6, max_seconds=2.0))
    prepare_dataset(raw, "default", root / "prep", progress=False)
    return root / "prep"


CASES = {
    "table1_smoothness": ["--methods", "bodiffusion,single_frame"],
    "table2_window": ["--windows", "1,41", "--no-fid"],
    "ddim_steps": ["--step-list", "2", "--samplers", "official,ddim,ddpm", "--no-fid"],
    "speed": [],
    "model_size": [],
    "quickstart": ["--no-fid"],
}


@pytest.mark.parametrize("name", list(CASES))
def test_experiment_runs_tiny(name, data, tmp_path, monkeypatch, capsys):
    import importlib

    monkeypatch.setenv("BODIFF_CACHE", str(tmp_path / "cache"))
    module = importlib.import_module(f"experiments.{name}")
    out = tmp_path / name
    argv = ["--tiny-test", "--quiet", "--data", str(data), "--out", str(out), *CASES[name]]
    assert module.main(argv) == 0
    table = (out / "table.md").read_text()
    results = json.loads((out / "results.json").read_text())
    assert table.startswith("# ") and table in capsys.readouterr().out
    if name == "table1_smoothness":
        assert set(results["methods"]) == {"BoDiffusion", "AvatarPoser, single frames"}
        # raw rows and rows with the same post-processing for every method
        assert "| BoDiffusion (raw) |" in table and "| AvatarPoser, single frames (+ " in table
        assert "FID (bodiff extractor)" in table and "FID (paper)" in table
    elif name == "table2_window":
        assert set(results["windows"]) == {"W = 1", "W = 41"}
    elif name == "ddim_steps":
        assert set(results["rows"]) == {"official 2", "ddim 2", "ddpm 2"}
        assert all(r["frames_per_s"] > 0 for r in results["rows"].values())
        assert (out / "pareto.png").is_file()
    elif name == "speed":
        assert all(m["forward"]["min_s"] > 0 for m in results["models"].values())
    elif name == "model_size":
        for m in results["models"].values():
            # the hand formula counts exactly the matmuls the jaxpr holds
            assert m["formula_gmacs"] == pytest.approx(m["jaxpr_gmacs"], rel=1e-9)
    elif name == "quickstart":
        assert (out / "sample.bvh").is_file() and (out / "sample.gif").is_file()
