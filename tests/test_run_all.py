"""experiments/run_all.py: the paper's orderings read off measured rows, both ways."""

from experiments import run_all


def _row(mpjpe, mpjre, jitter, mpjve=10.0, fid=1.0):
    return {"mpjpe_cm": mpjpe, "mpjre_deg": mpjre, "jitter_km_s3": jitter, "mpjve_cm_s": mpjve,
            "fid": fid}


def test_table1_orderings_say_which_claims_hold():
    methods = {
        "BoDiffusion": {"overall": _row(5.0, 3.0, 0.4), "post": _row(4.0, 3.0, 0.3)},
        "AvatarPoser, single frames": {"overall": _row(6.0, 3.5, 0.3),
                                       "post": _row(5.0, 3.4, 0.2)},
        "AvatarPoser, predicting sequences": {"overall": _row(7.0, 4.0, 0.9),
                                              "post": _row(6.0, 4.0, 0.5)},
        "BoDiffusion-UNet": {"overall": _row(5.5, 3.2, 0.5)},
    }
    lines = run_all.table1_orderings(methods)
    assert "- raw: BoDiffusion best on MPJPE: reproduces" in "\n".join(lines)
    assert any(ln.startswith("- raw: BoDiffusion best on Jitter: does not (AvatarPoser, "
                             "single frames is best)") for ln in lines)
    assert any("predicting sequences the least smooth: reproduces" in ln for ln in lines)
    assert any(ln.startswith("- raw: the UNet below the DiT (A.5): reproduces") for ln in lines)
    assert any(ln.startswith("- same post-processing: BoDiffusion best on MPJPE") for ln in lines)


def test_table2_orderings():
    windows = {f"W = {w}": {"window": w, "overall": _row(m, r, j)}
               for w, m, r, j in ((1, 9.0, 5.0, 2.0), (21, 6.0, 4.0, 0.8), (41, 5.0, 3.5, 0.5),
                                  (81, 5.5, 3.6, 0.6))}
    lines = run_all.table2_orderings(windows)
    assert lines[0].startswith("- W = 41 best on MPJPE: reproduces")
    assert lines[2].startswith("- jitter falling as W grows: does not")
