"""The batched runner agrees with the per-sequence functions it replaces, on several lengths
(one shorter than a window), several packing groups and two forced CPU devices."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from bodiff_jax.inference import batch as bi
from bodiff_jax import models
from bodiff_jax.inference import sequence as inference
from bodiff_jax.inference import smoothing
from bodiff_jax.inference import tracker_fit
from bodiff_jax.geometry.body_model import load_body_model
from bodiff_jax.configs import recipes
from bodiff_jax.data.synthetic import motion_set as synthetic
from bodiff_jax.data.prepare import prepare_sequence
from bodiff_jax.diffusion.schedule import DiffusionConfig

REPO = Path(__file__).resolve().parents[1]
LENGTHS = (30, 41, 100, 61, 150)  # 30 < W = 41: front-padded; 1 .. 7 windows at stride 20
DC = DiffusionConfig(predict="x0", learn_sigma=False)


@pytest.fixture(scope="module")
def seqs():
    model = load_body_model("default")
    config = synthetic.SyntheticConfig(min_seconds=3.0, max_seconds=3.0)
    return [prepare_sequence(synthetic.generate_sequence(s, config), model)
            for s in range(len(LENGTHS))]


@pytest.fixture(scope="module")
def tiny():
    cfg = recipes.bodiffusion_model(tiny_test=True)
    return models.init_params(jax.random.key(0), cfg), cfg


def _sparses(seqs):
    return [s["sparse"][:n] for s, n in zip(seqs, LENGTHS)]


def _keys():
    return [jax.random.fold_in(jax.random.key(0), i) for i in range(len(LENGTHS))]


@pytest.mark.parametrize("fusion", ["step", "taper"])
def test_packed_sampling_matches_one_sequence_at_a_time(seqs, tiny, fusion):
    params, cfg = tiny
    sampler, steps = "official", 3
    dc = dataclasses.replace(DC, fusion=fusion)
    sparses, keys = _sparses(seqs), _keys()
    ref = [np.asarray(inference.sample_sequence(params, cfg, s, k, steps=steps, stride=20,
                                                sampler=sampler, diffusion_config=dc))
           for s, k in zip(sparses, keys)]
    # 4 windows a group: the five sequences (1, 1, 4, 2, 7 windows) go into 4 groups
    assert len(bi.pack_windows(LENGTHS, 41, 20, 4)) == 4
    new = bi.sample_sequences(params, cfg, sparses, keys, steps=steps, stride=20,
                              sampler=sampler, diffusion_config=dc, group_windows=4)
    for a, b, n in zip(ref, new, LENGTHS):
        assert b.shape == (n, 22, 6)
        # the same noise and windows; only GEMMs with other row counts (float32 rounding,
        # measured 1.2e-7) tell the packed run from the per-sequence one
        np.testing.assert_allclose(b, a, atol=1e-5)


def test_smoothing_and_tracker_fit_match_the_per_sequence_functions(seqs):
    rng = np.random.default_rng(0)
    sparses = _sparses(seqs)
    poses = [s["x0"][:n] + 0.05 * rng.standard_normal((n, 22, 6)).astype(np.float32)
             for s, n in zip(seqs, LENGTHS)]
    smooth_ref = [np.asarray(smoothing.smooth_rotations(p, 1.0)) for p in poses]
    smooth_new = bi.smooth_many(poses, 1.0)
    for a, b in zip(smooth_ref, smooth_new):
        np.testing.assert_allclose(b, a, atol=1e-6)  # elementwise float32: fusion rounding
    # the longest (5 chunks of 32 frames) against the per-sequence fit: the chunked,
    # vmapped scan carries the same correction from frame to frame
    pick = [4]
    ref = [np.asarray(tracker_fit.fit_to_trackers(smooth_ref[i], sparses[i])) for i in pick]
    new = bi.fit_to_trackers_many(smooth_ref, sparses, chunk=32, group=2)
    assert [len(x) for x in new] == list(LENGTHS)
    for a, i in zip(ref, pick):
        # Gauss-Newton solves of 24 x 24 systems, batched: float32 rounding, measured 5e-7
        np.testing.assert_allclose(new[i], a, atol=1e-5)


MULTI_DEVICE = r"""
import json, sys
import jax, numpy as np
sys.path.insert(0, {tests!r})
from test_batch_inference import LENGTHS, DC
from bodiff_jax import models
from bodiff_jax.inference import batch as bi
from bodiff_jax.configs import recipes
from bodiff_jax.geometry.body_model import load_body_model
from bodiff_jax.data.synthetic import motion_set as synthetic
from bodiff_jax.data.prepare import prepare_sequence

config = synthetic.SyntheticConfig(min_seconds=3.0, max_seconds=3.0)
model = load_body_model("default")
sparses = [prepare_sequence(synthetic.generate_sequence(s, config), model)["sparse"][:n]
           for s, n in enumerate(LENGTHS)]
keys = [jax.random.fold_in(jax.random.key(0), i) for i in range(len(LENGTHS))]
cfg = recipes.experiment_config(recipes.bodiffusion_model(tiny_test=True), name="t",
                                data_root=None, budget_s=None, tiny_test=True)
params = models.init_params(jax.random.key(0), cfg.model)
run = lambda devs: bi.predict_sequences(params, cfg, sparses, keys, steps=2, smooth_sigma=1.0,
                                        group_windows=8, devices=devs)
one, two = run(jax.local_devices()[:1]), run(None)
print("RESULT" + json.dumps({{"devices": len(jax.local_devices()),
      "max_diff": max(float(np.abs(a - b).max()) for a, b in zip(one, two))}}))
"""


def test_two_local_devices_give_the_one_device_result(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    script = MULTI_DEVICE.format(tests=str(REPO / "tests"))
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT"))
    res = json.loads(line.removeprefix("RESULT"))
    assert res["devices"] == 2
    # a group's program and inputs do not depend on its device: bit-identical
    assert res["max_diff"] == 0.0
