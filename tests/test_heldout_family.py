"""experiments/heldout_family.py runs end to end at --tiny-test (a tiny held-out set of its own,
2 training steps a model) and reports test and heldout figures and their gap per model."""

import json

from experiments import heldout_family


def test_heldout_family_runs_tiny(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("BODIFF_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run"
    assert heldout_family.main(["--tiny-test", "--quiet", "--family", "kneel", "--out",
                                str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["family"] == "kneel"
    assert set(results["models"]) == {"new/BoDiffusion", "new/AvatarPoser"}
    for r in results["models"].values():
        gap = r["heldout"]["mpjpe_cm"] - r["test"]["mpjpe_cm"]
        assert abs(r["gap_heldout_minus_test"]["mpjpe_cm"] - gap) < 1e-9
    assert "MPJPE heldout kneel [cm]" in (out / "table.md").read_text()
    assert "Held-out family: kneel" in capsys.readouterr().out
