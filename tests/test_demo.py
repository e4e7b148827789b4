"""`bodiff demo --tiny-test` end to end from an empty cache: the synthetic set is built, both
models train, the table, the GIF and the plots are written and the table is printed."""

import json

import numpy as np
from PIL import Image

from bodiff_jax.commands import demo


def test_demo_tiny_end_to_end(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("BODIFF_CACHE", str(tmp_path / "empty_cache"))  # a fresh install
    out = tmp_path / "demo"
    assert demo.main(["--tiny-test", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| BoDiffusion |" in printed and "| AvatarPoser |" in printed
    assert "Published" in printed and "demo.gif" in printed
    for name in ("table.md", "results.json", "metrics.json", "metrics.md", "demo.gif",
                 "demo_frame.png", "per_joint_error.png"):
        assert (out / name).is_file(), name
    with Image.open(out / "demo.gif") as gif:
        assert gif.n_frames >= 2 and gif.size[0] > 2 * gif.size[1]  # three panels side by side
    results = json.loads((out / "results.json").read_text())
    for method in ("BoDiffusion", "AvatarPoser"):
        overall = results["methods"][method]["overall"]
        assert np.isfinite(overall["mpjpe_cm"]) and np.isfinite(overall["fid"])
    # each method records what it was evaluated with: the filter and tracker fit are ours only
    options = {m: results["methods"][m]["options"] for m in ("BoDiffusion", "AvatarPoser")}
    assert options["BoDiffusion"]["fit_trackers"] is True
    assert options["AvatarPoser"]["fit_trackers"] is False
    assert options["AvatarPoser"]["smooth_sigma"] == 0.0
    assert (tmp_path / "empty_cache" / "synthetic_demo_tiny").is_dir()
    # a second run trains afresh in the same directory (no resume of the old checkpoints)
    assert demo.main(["--tiny-test", "--out", str(out), "--no-gif", "--no-fid"]) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["methods"]["BoDiffusion"]["train"]["reused"] is False
    assert demo.main(["--tiny-test", "--out", str(out), "--reuse", "--no-gif",
                      "--no-fid"]) == 0
    assert json.loads((out / "results.json").read_text())[
        "methods"]["BoDiffusion"]["train"]["reused"] is True
