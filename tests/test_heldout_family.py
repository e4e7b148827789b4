"""experiments/heldout_family.py runs end to end at --tiny-test (a tiny held-out set of its own,
2 training steps a model), with --augment: the new set's two models and the two trained with
the recipe's augmentation, test and heldout figures and their gap per model, in the table of
docs/synthetic_data.md."""

import json

from bodiff_jax.configs import recipes
from experiments import heldout_family


def test_heldout_family_runs_tiny_with_augmentation(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("BODIFF_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run"
    assert heldout_family.main(["--tiny-test", "--quiet", "--family", "kneel", "--augment",
                                "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["family"] == "kneel"
    assert set(results["models"]) == {"new/BoDiffusion", "new/AvatarPoser",
                                      "new_aug/BoDiffusion", "new_aug/AvatarPoser"}
    for r in results["models"].values():
        gap = r["heldout"]["mpjpe_cm"] - r["test"]["mpjpe_cm"]
        assert abs(r["gap_heldout_minus_test"]["mpjpe_cm"] - gap) < 1e-9
    # the augmented models were trained with the recipe's augmentation, the others without
    for name, r in results["models"].items():
        want = recipes.RECIPE_AUGMENT if name.startswith("new_aug") else None
        assert r["train"]["augment"]["yaw"] is (want is not None)
        if want is not None:
            assert r["train"]["augment"]["mirror_prob"] == want.mirror_prob
            assert tuple(r["train"]["augment"]["stretch"]) == want.stretch
    saved = json.loads((out / "new_aug" / "bodiffusion" / "config.json").read_text())
    assert saved["data"]["augment"]["mirror_prob"] == recipes.RECIPE_AUGMENT.mirror_prob
    table = (out / "table.md").read_text()
    assert "| " + " | ".join(heldout_family.HEADERS) + " |" in table
    rows = [line.split(" | ")[0].lstrip("| ") for line in table.splitlines()
            if line.startswith(("| AvatarPoser", "| BoDiffusion"))]
    assert rows == ["AvatarPoser, new set (2 steps)",
                    "AvatarPoser, new set + augmentation (2 steps)",
                    "BoDiffusion, new set (2 steps)",
                    "BoDiffusion, new set + augmentation (2 steps)"]
    assert "augmentation: yaw, mirror 0.5, stretch 0.8-1.25" in table
    assert "Held-out family: kneel" in capsys.readouterr().out
