"""`bodiff demo --tiny-test` end to end from an empty cache: the synthetic set is built, both
models train, the table (every method raw and with the same post-processing), the GIF and the
plots are written and the table is printed."""

import json

import numpy as np
from PIL import Image

from bodiff_jax.commands import demo


def test_demo_tiny_end_to_end(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("BODIFF_CACHE", str(tmp_path / "empty_cache"))  # a fresh install
    out = tmp_path / "demo"
    assert demo.main(["--tiny-test", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    post = "(+ a 1-frame Gaussian filter, then the tracker fit)"
    for method in ("BoDiffusion", "AvatarPoser"):
        assert f"| {method} (raw) |" in printed and f"| {method} {post} |" in printed
    assert "Published" in printed and "demo.gif" in printed
    for name in ("table.md", "results.json", "metrics.json", "metrics.md", "demo.gif",
                 "demo_frame.png", "per_joint_error.png"):
        assert (out / name).is_file(), name
    with Image.open(out / "demo.gif") as gif:
        assert gif.n_frames >= 2 and gif.size[0] > 2 * gif.size[1]  # three panels side by side
    results = json.loads((out / "results.json").read_text())
    rows = [f"{m} {kind}" for kind in ("(raw)", post) for m in ("BoDiffusion", "AvatarPoser")]
    assert list(results["methods"]) == rows  # raw rows first, nothing else
    for row in rows:
        overall = results["methods"][row]["overall"]
        assert np.isfinite(overall["mpjpe_cm"]) and np.isfinite(overall["fid"])
    # every row records what it was evaluated with: both methods get the same help
    options = {m: results["methods"][m]["options"] for m in rows}
    for m in ("BoDiffusion", "AvatarPoser"):
        assert options[f"{m} (raw)"]["fit_trackers"] is False
        assert options[f"{m} (raw)"]["smooth_sigma"] == 0.0
        assert options[f"{m} {post}"]["fit_trackers"] is True
        assert options[f"{m} {post}"]["smooth_sigma"] == 1.0
    # the post-processing changes the predictions (the tracker fit puts the hands on the
    # controllers: a smaller hand error than raw)
    for m in ("BoDiffusion", "AvatarPoser"):
        assert results["methods"][f"{m} {post}"]["overall"]["hand_pe_cm"] < \
            results["methods"][f"{m} (raw)"]["overall"]["hand_pe_cm"]
    assert (tmp_path / "empty_cache" / "synthetic_demo_tiny").is_dir()
    # a second run trains afresh in the same directory (no resume of the old checkpoints)
    assert demo.main(["--tiny-test", "--out", str(out), "--no-gif", "--no-fid"]) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["methods"]["BoDiffusion (raw)"]["train"]["reused"] is False
    assert demo.main(["--tiny-test", "--out", str(out), "--reuse", "--no-gif",
                      "--no-fid"]) == 0
    assert json.loads((out / "results.json").read_text())[
        "methods"]["BoDiffusion (raw)"]["train"]["reused"] is True
