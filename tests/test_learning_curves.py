"""experiments/learning_curves.py end to end at its --tiny-test size: both toy models trained
once with snapshots at 2 s and 4 s of training, every snapshot evaluated, the files written;
a second run reuses the snapshots (trains nothing), --evaluate-only too; bad marks exit 2."""

from __future__ import annotations

import json

from PIL import Image

from experiments import learning_curves as lc


def test_learning_curves_tiny_end_to_end(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("BODIFF_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "curves"
    argv = ["--tiny-test", "--quiet", "--marks", "2", "4", "--out", str(out)]
    assert lc.main(argv) == 0
    printed = capsys.readouterr().out
    results = json.loads((out / "results.json").read_text())
    assert results["marks_s"] == [2.0, 4.0]
    assert set(results["models"]) == {"bodiffusion", "avatarposer"}
    for entry in results["models"].values():
        rows = entry["snapshots"]
        assert [r["mark_s"] for r in rows] == [2.0, 4.0]
        assert rows[0]["step"] < rows[1]["step"]
        assert rows[0]["reached"] and rows[0]["train_s"] >= 2.0
        for r in rows:
            assert r["mpjpe_cm"] > 0 and r["gt_jitter_km_s3"] > 0
            assert set(lc.TABLE_METRICS) <= set(r)
        assert entry["train"]["steps"] == rows[1]["step"]  # the last snapshot: the final state
    # both models under the same conditions: one set of options, one filter width
    bod, ap = (results["models"][k] for k in ("bodiffusion", "avatarposer"))
    assert bod["eval_options"] == ap["eval_options"]
    assert bod["smooth_sigma"] == ap["smooth_sigma"] == lc.DEFAULT_SMOOTH_SIGMA > 0
    for key in ("machine_start", "machine_end"):
        assert isinstance(results[key]["avx512"], bool) and results[key]["cpu"]
    table = (out / "table.md").read_text()
    body = [line for line in table.splitlines() if line.startswith("| ")][1:]
    assert sorted((line.split(" | ")[0][2:], line.split(" | ")[1], line.split(" | ")[2])
                  for line in body) == sorted(
        (m, kind, mark) for m in ("AvatarPoser", "BoDiffusion")
        for kind in ("raw", "post-processed") for mark in ("2", "4"))
    assert "curves cross (raw):" in printed and "curves cross (same post-processing):" in \
        printed and "[machine at start]" in printed
    assert "AVX-512" in printed and table in printed
    with Image.open(out / "learning_curves.png") as img:
        img.verify()
        assert img.format == "PNG" and img.size[0] > 300

    # every snapshot present: nothing trained again; --evaluate-only evaluates them again
    before = {k: e["snapshots"][1]["step"] for k, e in results["models"].items()}
    assert lc.main(argv) == 0
    again = json.loads((out / "results.json").read_text())
    assert all(e["train"] is None for e in again["models"].values())
    assert {k: e["snapshots"][1]["step"] for k, e in again["models"].items()} == before
    assert lc.main([*argv, "--evaluate-only", "--models", "avatarposer"]) == 0
    only = json.loads((out / "results.json").read_text())
    assert list(only["models"]) == ["avatarposer"]

    def same(rows):  # evaluated again: the same numbers (seeded, CPU), not the same seconds
        return [{k: v for k, v in r.items() if k != "eval_s"} for r in rows]

    assert same(only["models"]["avatarposer"]["snapshots"]) == same(
        again["models"]["avatarposer"]["snapshots"])


def test_bad_marks_and_missing_snapshots_are_user_errors(tmp_path, capsys):
    out = tmp_path / "curves"
    assert lc.main(["--marks", "60", "30", "--out", str(out)]) == 2
    assert "--marks" in capsys.readouterr().err
    assert lc.main(["--marks", "-5", "--out", str(out)]) == 2
    assert lc.main(["--tiny-test", "--evaluate-only", "--marks", "2", "--out", str(out),
                    "--quiet"]) == 2
    assert "no snapshot to evaluate" in capsys.readouterr().err


def test_curves_cross_is_the_first_mark_bodiffusion_is_ahead():
    def entry(values):
        return {"snapshots": [{"mark_s": m, "mpjpe_cm": v} for m, v in values]}

    models = {"bodiffusion": entry([(60, 9.0), (150, 6.0), (300, 4.0)]),
              "avatarposer": entry([(60, 7.0), (150, 6.5), (300, 6.0)])}
    assert lc.curves_cross(models) == 150
    models["bodiffusion"] = entry([(60, 9.0), (150, 8.0), (300, 7.0)])
    assert lc.curves_cross(models) is None
    assert lc.curves_cross({"bodiffusion": models["bodiffusion"]}) is None
