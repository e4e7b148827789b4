"""Training loop: one and a few steps, learning, bitwise resume, configs, CLI, multi-device.

Every in-process run uses the same tiny model and optimiser settings, so the train step is
compiled once for the whole file (train._cached_step_fns); the data is a small in-memory
split of smooth joint-angle curves (`MemorySplit`), learnable in a few hundred steps.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bodiff_jax import config as config_lib
from bodiff_jax import models
from bodiff_jax.training import steps, train, train_clock
from bodiff_jax.config import DataConfig, ExperimentConfig, TrainConfig
from bodiff_jax.models import DiTConfig

TESTS_DIR = Path(__file__).parent
REPO = TESTS_DIR.parent
WINDOW = 16


class MemorySplit:
    """A PreparedSplit stand-in held in memory: `num_seq` sequences of `frames` frames of
    smooth per-joint curves (x0 (N, 22, 6)), with the sparse signal built from the tracked
    joints' curves (so the condition carries information about x0)."""

    def __init__(self, num_seq: int = 4, frames: int = 96, seed: int = 0):
        rng = np.random.default_rng(seed)
        n = num_seq * frames
        t = np.arange(n, dtype=np.float64)[:, None, None]  # (N, 1, 1)
        phase = rng.uniform(0, 2 * np.pi, (1, 22, 6))
        freq = rng.uniform(0.02, 0.08, (1, 22, 6))
        self.x0 = (0.6 * np.sin(freq * t + phase)).astype(np.float32)  # (N, 22, 6)
        tracked = self.x0[:, [15, 20, 21]].reshape(n, 18)
        self.sparse = np.concatenate([tracked, np.roll(tracked, 1, 0), tracked], -1)  # (N, 54)
        self.sparse = self.sparse.astype(np.float32)
        self.positions = np.zeros((n, 22, 3), np.float32)
        self.offsets = np.arange(0, n + 1, frames, dtype=np.int64)
        self.names = [f"seq{i}" for i in range(num_seq)]

    def __len__(self):
        return len(self.names)

    def sequence(self, i: int) -> dict:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return {"x0": self.x0[a:b], "sparse": self.sparse[a:b],
                "positions": self.positions[a:b], "name": self.names[i]}


SPLITS = (MemorySplit(seed=0), MemorySplit(num_seq=2, seed=1))


def tiny_config(**train_kw) -> ExperimentConfig:
    """The file's one model: DiT 1 x 128, W = 16, batch 8, lr 3e-3 with warmup."""
    kw = {"lr": 3e-3, "lr_scale_by_devices": False, "batch_size": 8, "warmup_steps": 10,
          "ema_decay": 0.99, "grad_clip": 1.0, "num_steps": 4, "log_every": 2,
          "eval_every": 0, "ckpt_every": 2, "keep_checkpoints": 2, "val_batches": 1,
          "progress_bar": False}
    kw.update(train_kw)
    return ExperimentConfig(
        name="test-tiny",
        model=DiTConfig(width=128, depth=1, heads=4, window=WINDOW),
        data=DataConfig(window=WINDOW),
        train=TrainConfig(**kw),
    )


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def assert_trees_equal(a, b):
    """Same structure and bitwise the same leaves (on the host)."""
    chex.assert_trees_all_equal(jax.device_get(a), jax.device_get(b))


# ---------------------------------------------------------------------------------------------


def test_one_step_writes_config_metrics_events_and_checkpoint(tmp_path, monkeypatch):
    cfg = tiny_config(num_steps=1, eval_every=1, ckpt_every=1, eval_sample_frames=24,
                      eval_sample_steps=2)
    sampled = []
    sample = train.sample_sequence

    def keep_sample(*args, **kw):  # the validation clip the MPJPE is computed from
        sampled.append(np.asarray(sample(*args, **kw)))
        return sampled[-1]

    monkeypatch.setattr(train, "sample_sequence", keep_sample)
    state = train.train_and_evaluate(cfg, tmp_path, splits=SPLITS)
    assert int(state.step) == 1
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(state.params))
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved == config_lib.to_dict(cfg)
    records = read_jsonl(tmp_path / "metrics.jsonl")
    train_rec = next(r for r in records if "loss" in r)
    for key in ("loss", "mse", "vb", "grad_norm", "lr"):
        assert np.isfinite(train_rec[key]), key
    assert train_rec["lr"] == 0.0  # warmup starts at 0 at step 0
    val = next(r for r in records if "val/loss" in r)
    assert np.isfinite(val["val_ema/loss"])
    # The split's ground-truth positions are all 0, so the sampled clip's head-aligned MPJPE
    # is the mean distance of its joints from the head joint, recomputed here in NumPy from
    # the sampled rotations (default skeleton); float32 FK against float64: ~1e-5 cm. The 6D
    # is decoded by the project's decoder: a 1-step model's clipped samples contain parallel
    # 6D columns, whose completion is that decoder's own rule.
    from bodiff_jax.geometry import geometry_np
    from bodiff_jax.geometry import rotations
    from bodiff_jax.geometry import skeleton

    assert len(sampled) == 1 and sampled[0].shape == (24, 22, 6)
    mats = np.asarray(rotations.sixd_to_matrix(jnp.asarray(sampled[0])), np.float64)
    _, pos = geometry_np.forward_kinematics(mats)
    want = 100 * np.linalg.norm(pos - pos[:, skeleton.HEAD:skeleton.HEAD + 1], axis=-1).mean()
    assert val["val_ema/sample_mpjpe_cm"] == pytest.approx(want, abs=1e-3), val
    # and any pose lies between the skeleton's bounds: the mean over joints of the bone path
    # to the head (83.0 cm) and of the reverse triangle bound 2 max bone - path (1.2 cm)
    assert 1.2 < want < 83.0
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))
    assert (tmp_path / "checkpoints" / "1" / "params").is_dir()


def test_few_steps_resume_is_bitwise_identical(tmp_path):
    # Uninterrupted: 8 steps. Interrupted: 4 steps (a run that ends), then a new call to 8.
    full = train.train_and_evaluate(tiny_config(num_steps=8), tmp_path / "full", splits=SPLITS)
    train.train_and_evaluate(tiny_config(num_steps=4), tmp_path / "split", splits=SPLITS)
    resumed = train.train_and_evaluate(tiny_config(num_steps=8), tmp_path / "split",
                                       splits=SPLITS)
    assert int(full.step) == int(resumed.step) == 8
    assert_trees_equal(full, resumed)  # CPU XLA is deterministic: exact equality
    steps = sorted(int(p.name) for p in (tmp_path / "split" / "checkpoints").iterdir())
    assert steps == [6, 8]  # keep_checkpoints = 2
    records = [r for r in read_jsonl(tmp_path / "split" / "metrics.jsonl") if "loss" in r]
    assert [r["step"] for r in records] == [2, 4, 6, 8]  # appended across the two runs
    assert all(r["steps_per_s"] > 0 for r in records)


@pytest.fixture(scope="module")
def synthetic_splits(tmp_path_factory):
    """A small real synthetic set (6 train / 2 test sequences), generated and prepared."""
    from bodiff_jax.geometry.body_model import load_body_model
    from bodiff_jax.data.synthetic import motion_set as synthetic
    from bodiff_jax.data.prepare import prepare_dataset
    from bodiff_jax.data.splits import open_split

    base = tmp_path_factory.mktemp("synthetic")
    root = synthetic.write_synthetic_set(base / "raw", num_train=6, num_test=2, seed=0)
    prepare_dataset(root, load_body_model("default"), base / "prepared", progress=False)
    return open_split(base / "prepared", "train"), open_split(base / "prepared", "test")


def test_loss_falls_over_a_few_hundred_steps_on_the_synthetic_set(tmp_path, synthetic_splits):
    cfg = tiny_config(num_steps=300, log_every=20, ckpt_every=0)
    train.train_and_evaluate(cfg, tmp_path, splits=synthetic_splits)
    losses = [r["loss"] for r in read_jsonl(tmp_path / "metrics.jsonl") if "loss" in r]
    first, last = losses[0], float(np.mean(losses[-3:]))
    # means over 20 steps (x3 at the end) of a batch of 8: noise about +-10 %; measured
    # 0.93 -> 0.115 (0.124x; the run is deterministic on one CPU), and +-10 % on each end
    # makes at most 0.124 * 1.1 / 0.9 = 0.152x
    assert last < 0.155 * first, losses


def test_a_model_table_row_trains_with_its_own_loss_and_init(tmp_path, monkeypatch):
    @dataclasses.dataclass(frozen=True, kw_only=True)
    class LinearConfig:  # a stand-in for a baseline (AvatarPoser) config
        window: int = WINDOW

    def init_fn(key, model_config):
        return {"w": 0.01 * jax.random.normal(key, (54, 22 * 6))}

    def loss_fn(params, key, batch):
        del key
        pred = batch["sparse"] @ params["w"]  # (B, W, 132)
        err = jnp.mean((pred - batch["x0"].reshape(pred.shape)) ** 2)
        return err, {"l2": err}

    # a row of the model table for this test only: monkeypatch restores the table afterwards
    monkeypatch.setitem(models.MODELS, LinearConfig, models.ModelSpec(
        init=init_fn, apply=lambda p, c, s: s @ p["w"], kind="regressor",
        name=lambda c: "Linear"))
    cfg = dataclasses.replace(tiny_config(num_steps=30, log_every=10, ckpt_every=0),
                              model=LinearConfig())
    with pytest.raises(ValueError, match="no training loss for the regressor LinearConfig"):
        train.train_and_evaluate(cfg, tmp_path / "no_loss", splits=SPLITS)
    state = train.train_and_evaluate(cfg, tmp_path, splits=SPLITS, loss_fn=loss_fn)
    assert set(state.params) == {"w"}
    records = read_jsonl(tmp_path / "metrics.jsonl")
    assert records[-1]["l2"] < records[0]["l2"]
    assert config_lib.from_dict(json.loads((tmp_path / "config.json").read_text())) == cfg


def test_time_budget_stops_with_a_checkpoint(tmp_path):
    cfg = tiny_config(num_steps=100_000, time_budget_s=1e-3, ckpt_every=0)
    state = train.train_and_evaluate(cfg, tmp_path, splits=SPLITS)
    step = int(state.step)
    assert 1 <= step < 100_000
    assert (tmp_path / "checkpoints" / str(step)).is_dir()


# ---------------------------------------------------------------------------------------------
# Optimiser and configs


def test_lr_schedules_warmup_cosine_and_device_scaling():
    tc = TrainConfig(lr=1e-3, warmup_steps=10, lr_schedule="cosine", num_steps=110)
    sched = steps.make_lr_schedule(tc, num_devices=1)
    np.testing.assert_allclose(float(sched(0)), 0.0)
    np.testing.assert_allclose(float(sched(5)), 5e-4, rtol=1e-6)  # float32 schedule math
    np.testing.assert_allclose(float(sched(10)), 1e-3, rtol=1e-6)
    np.testing.assert_allclose(float(sched(60)), 5e-4, rtol=1e-5)  # half way down the cosine
    assert float(sched(110)) < 1e-9
    official = TrainConfig()
    np.testing.assert_allclose(float(steps.make_lr_schedule(official, 8)(123)), 8e-5,
                               rtol=1e-6)  # lr 1e-5 times 8 devices


def test_grad_clip_bounds_the_update():
    tc = TrainConfig(lr=1.0, grad_clip=0.5, lr_scale_by_devices=False, adam_b1=0.0)
    opt = steps.make_optimizer(tc)
    params = {"w": jnp.zeros(3)}
    state = opt.init(params)
    _, state = opt.update({"w": jnp.array([30.0, 40.0, 0.0])}, state, params)
    # the clip state is first in the chain: the gradient Adam saw has norm 0.5
    nu = state[1][0].nu["w"]
    np.testing.assert_allclose(float(jnp.sqrt(jnp.sum(nu / (1 - 0.999)))), 0.5, rtol=1e-5)


@pytest.mark.parametrize("name", ["tiny", "official"])
def test_presets_round_trip_through_json(name):
    from bodiff_jax.configs import get_config

    cfg = get_config(name)
    assert config_lib.from_dict(json.loads(json.dumps(config_lib.to_dict(cfg)))) == cfg


def test_official_preset_is_the_paper_run():
    from bodiff_jax.configs import get_config

    cfg = get_config("official")
    assert cfg.model == DiTConfig.official()
    t = cfg.train
    assert (t.lr, t.batch_size, t.ema_decay, t.weight_decay, t.num_steps) == (
        1e-5, 512, 0.9999, 0.0, 600_000)


def test_from_dict_names_unknown_keys_and_types():
    d = config_lib.to_dict(tiny_config())
    d["train"]["lerning_rate"] = 1.0
    with pytest.raises(ValueError, match="train.lerning_rate"):
        config_lib.from_dict(d)
    d = config_lib.to_dict(tiny_config())
    d["model"]["type"] = "NoSuchConfig"
    with pytest.raises(ValueError, match="NoSuchConfig"):
        config_lib.from_dict(d)


def test_cli_dotted_overrides_print_and_help(capsys, tmp_path):
    from bodiff_jax.commands import train as cmd

    cfg, _ = cmd.resolve_config(["--config", "tiny", "--train.lr", "3e-5", "--model.width",
                                 "96", "--model.heads", "4", "--train.grad-clip", "none",
                                 "--train.num-steps", "2e3", "--train.lr-schedule", "constant",
                                 "--model.adaln-zero", "true", "--name", "x"])
    assert (cfg.train.lr, cfg.model.width, cfg.train.grad_clip) == (3e-5, 96, None)
    assert (cfg.train.num_steps, cfg.train.lr_schedule, cfg.model.adaln_zero) == (
        2000, "constant", True)
    assert cfg.name == "x"
    assert cmd.main(["--config", "tiny", "--print-config", "--train.seed", "7"]) == 0
    assert json.loads(capsys.readouterr().out)["train"]["seed"] == 7
    assert cmd.main(["--train.lr", "fast", "--print-config"]) == 2
    assert "--train.lr" in capsys.readouterr().err
    assert cmd.main(["--data.window", "81", "--print-config"]) == 2  # model.window stays 41
    assert "model.window" in capsys.readouterr().err
    saved = tmp_path / "config.json"
    saved.write_text(json.dumps(config_lib.to_dict(cfg)))
    assert cmd.resolve_config(["--config", str(saved)])[0] == cfg
    with pytest.raises(SystemExit) as exit_info:
        cmd.main(["--config", "official", "--help"])
    assert exit_info.value.code == 0
    assert "--train.ema-decay" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------
# Multi-device (subprocess: the device count is fixed when JAX starts)

MULTI_DEVICE_SCRIPT = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, {tests!r})
    import jax, numpy as np
    from bodiff_jax.training import train
    from bodiff_jax.training import steps
    from test_train import MemorySplit, tiny_config
    from bodiff_jax.data.windows import WindowSampler
    assert jax.device_count() == 2, jax.devices()
    cfg = tiny_config(warmup_steps=0, num_steps=2)  # a real first update (lr 3e-3)
    x0, sparse = WindowSampler(MemorySplit(), window=16, batch_size=8, seed=3).next()
    key = jax.random.key(0)
    results = {{}}
    for n in (1, 2):  # the step functions train_and_evaluate uses, on 1 and on 2 devices
        mesh = steps.make_mesh(jax.devices()[:n])
        opt, step_fn, _ = train._cached_step_fns(train._step_key(cfg), mesh)
        rep = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
        state = jax.device_put(
            steps.init_train_state(key, steps.make_init_fn(cfg), opt), rep)
        batch = steps.shard_batch({{"x0": x0, "sparse": sparse}}, mesh)
        assert len(batch["x0"].sharding.device_set) == n
        state, metrics = step_fn(state, key, batch)
        results[n] = (jax.device_get(metrics), jax.device_get(state.params))
    (m1, p1), (m2, p2) = results[1], results[2]
    diffs = [np.abs(a - b).ravel() for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p2))]
    out = {{
        "loss": [float(m1["loss"]), float(m2["loss"])],
        "grad_norm": [float(m1["grad_norm"]), float(m2["grad_norm"])],
        "param_max_abs_diff": float(max(d.max() for d in diffs)),
        "param_mean_abs_diff": float(np.mean(np.concatenate(diffs))),
    }}
    # the whole loop on 2 devices (same compiled step), resumed from a replicated checkpoint
    wd = sys.argv[1]
    train.train_and_evaluate(cfg, wd, splits=(MemorySplit(), None))
    state = train.train_and_evaluate(tiny_config(warmup_steps=0, num_steps=3), wd,
                                     splits=(MemorySplit(), None))
    out["resumed_step"] = int(state.step)
    out["param_devices"] = len(jax.tree.leaves(state.params)[0].sharding.device_set)
    print("RESULT" + json.dumps(out))
""")


def test_two_devices_match_one_device(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    script = MULTI_DEVICE_SCRIPT.format(tests=str(TESTS_DIR))
    proc = subprocess.run([sys.executable, "-c", script, str(tmp_path / "wd")], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT"))
    res = json.loads(line.removeprefix("RESULT"))
    # float32 sums split over 2 devices change the reduction order: ~1e-7 relative
    np.testing.assert_allclose(res["loss"][0], res["loss"][1], rtol=1e-5)
    np.testing.assert_allclose(res["grad_norm"][0], res["grad_norm"][1], rtol=1e-5)
    # Adam's first step moves each weight by lr * g / (|g| + eps) ~ lr * sign(g): a gradient
    # within float noise of 0 may flip sign (at most 2 lr), every other weight agrees to ~1e-7
    assert res["param_max_abs_diff"] <= 2 * 3e-3 + 1e-6
    assert res["param_mean_abs_diff"] <= 1e-6
    assert res["resumed_step"] == 3 and res["param_devices"] == 2


def test_benchmark_torch_reference_is_the_same_network_and_loss():
    # benchmarks/train_step.py compares speed against benchmarks/torch_reference.py: check
    # that it computes the same function (weights moved through the official state dict)
    import torch  # in the test extra
    sys.path.insert(0, str(REPO / "benchmarks"))
    import torch_reference as ref

    from bodiff_jax.io.convert import export_official_state_dict
    from bodiff_jax.diffusion.schedule import DiffusionConfig, make_schedule
    from bodiff_jax.training.losses import training_losses
    from bodiff_jax.models import denoise, init_params

    cfg = DiTConfig(width=48, depth=2, heads=4)
    params = init_params(jax.random.key(0), cfg)
    rename = {"input_process.poseEmbedding": "input_proj", "out.poseFinal": "output_proj",
              "out.featsFinal": "feats_out", "embed_timestep.mlp.0": "t_fc1",
              "embed_timestep.mlp.2": "t_fc2", "cond_emb.projections": "cond_proj",
              ".attn.": ".", ".mlp.": ".", "adaLN_modulation": "adaln"}
    state = {}
    for name, value in export_official_state_dict(params, cfg).items():
        for a, b in rename.items():
            name = name.replace(a, b)
        state[name] = torch.tensor(np.asarray(value))
    model = ref.TorchDiT(width=48, depth=2, heads=4)
    model.load_state_dict(state, strict=True)
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-1, 1, (3, 41, 22, 6)).astype(np.float32)
    sparse = rng.normal(size=(3, 41, 54)).astype(np.float32)
    noise = rng.normal(size=x0.shape).astype(np.float32)
    t = np.array([0, 17, 999])  # t = 0 takes the discretized-NLL branch
    out_jax = denoise(params, cfg, jnp.asarray(x0), jnp.asarray(t), jnp.asarray(sparse))
    out_torch = model(torch.tensor(x0), torch.tensor(t), torch.tensor(sparse)).detach()
    # float32 GEMMs in different orders: ~1e-7 of outputs of size ~1
    np.testing.assert_allclose(np.asarray(out_jax), out_torch.numpy(), atol=1e-5)
    loss_jax = training_losses(lambda a, b, c: denoise(params, cfg, a, b, c),
                               make_schedule(DiffusionConfig()), jnp.asarray(x0),
                               jnp.asarray(sparse), jnp.asarray(t), jnp.asarray(noise))["loss"]
    loss_torch = ref.Diffusion().loss(model, torch.tensor(x0), torch.tensor(sparse),
                                      t=torch.tensor(t), noise=torch.tensor(noise))
    np.testing.assert_allclose(float(jnp.mean(loss_jax)), float(loss_torch.detach()),
                               rtol=1e-5)  # same float32 formulas


# ---------------------------------------------------------------------------------------------
# Time budget


def test_time_budget_lays_the_schedule_over_the_steps_it_fits(tmp_path, capsys):
    # warm-up 50 of num_steps 100,000: the budget's schedule must shorten both to what fits
    cfg = tiny_config(num_steps=100_000, time_budget_s=3.0, ckpt_every=0, warmup_steps=50,
                      lr_schedule="cosine", log_every=1, val_batches=0)
    state = train.train_and_evaluate(cfg, tmp_path, splits=SPLITS)
    step = int(state.step)
    assert 1 < step < 100_000
    records = [r for r in read_jsonl(tmp_path / "metrics.jsonl") if "lr" in r]
    lrs = [r["lr"] for r in records]
    assert max(lrs) > 0.5 * cfg.train.lr  # the warm-up ended inside the budget
    assert lrs[-1] < 0.5 * max(lrs)  # and the cosine decayed before it ran out
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith(f"[train] stopped at step {step} after")
    assert "budget (schedule over" in last


def test_short_run_says_so_in_its_last_line(tmp_path, capsys):
    cfg = tiny_config(num_steps=3, warmup_steps=10, ckpt_every=0, val_batches=0)
    train.train_and_evaluate(cfg, tmp_path, splits=SPLITS)
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert "WARNING" in last and "only 3 steps" in last and "inside the warm-up" in last


def test_schedule_length_is_an_argument_of_the_compiled_step():
    tc = TrainConfig(lr=1e-3, warmup_steps=10, lr_schedule="cosine", num_steps=110)
    # lr_at with traced lengths equals the optax schedule of the same length
    import optax

    f = jax.jit(lambda s, n, w: steps.lr_at(tc, s, n, w))
    for total, warm in ((110, 10), (40, 4)):
        ref = optax.warmup_cosine_decay_schedule(0.0, 1e-3, warm, total, 0.0)
        for s in (0, 3, warm, (warm + total) // 2, total - 1, total + 5):
            np.testing.assert_allclose(float(f(s, total, warm)), float(ref(s)), rtol=1e-5,
                                       atol=1e-10)
    assert f._cache_size() == 1  # one trace for both lengths


def test_budget_flag_sets_the_time_budget():
    from bodiff_jax.commands import train as cmd

    cfg, _ = cmd.resolve_config(["--config", "tiny", "--budget-s", "30"])
    assert cfg.train.time_budget_s == 30.0
    assert cmd.main(["--budget-s", "0", "--print-config"]) == 2


def test_bfloat16_compute_keeps_float32_master_weights():
    from bodiff_jax.data.windows import WindowSampler

    key = jax.random.key(0)
    x0, sparse = WindowSampler(SPLITS[0], window=WINDOW, batch_size=8, seed=3).next()
    out = {}
    for dtype in ("float32", "bfloat16"):
        cfg = tiny_config(warmup_steps=0, compute_dtype=dtype)
        mesh = steps.make_mesh(jax.devices()[:1])
        opt, step_fn, _ = train._cached_step_fns(train._step_key(cfg), mesh)
        state = steps.init_train_state(key, steps.make_init_fn(cfg), opt)
        batch = steps.shard_batch({"x0": x0, "sparse": sparse}, mesh)
        new, metrics = step_fn(state, key, batch)
        dtypes = {a.dtype for a in jax.tree.leaves((new.params, new.opt_state, new.ema_params))
                  if jnp.issubdtype(a.dtype, jnp.floating)}
        assert dtypes == {jnp.dtype(jnp.float32)}, dtype
        out[dtype] = (float(metrics["loss"]), float(metrics["grad_norm"]))
    (l32, g32), (l16, g16) = out["float32"], out["bfloat16"]
    assert np.isfinite(l16) and l16 != l32  # bf16 GEMMs ran, and agree to bf16 precision
    np.testing.assert_allclose(l16, l32, rtol=3e-2)
    np.testing.assert_allclose(g16, g32, rtol=1e-1)


def test_auto_compute_dtype_is_bfloat16_only_where_the_hardware_has_it(monkeypatch):
    """"auto" resolves per platform and CPU flags; on a (pretended) AMX CPU the step is
    built as the bfloat16 step, on an AVX2 CPU as the float32 one."""
    from bodiff_jax.configs import recipes

    dit, ap = tiny_config(compute_dtype="auto"), recipes.experiment_config(
        recipes.avatarposer_model("single_frame"), name="t", data_root=None, budget_s=None,
        tiny_test=True)
    amx, avx2 = frozenset({"avx512f", "amx_bf16"}), frozenset({"avx2", "fma"})
    assert train.resolve_compute_dtype(dit, "cpu", amx) == "bfloat16"
    assert train.resolve_compute_dtype(dit, "cpu", avx2) == "float32"
    assert train.resolve_compute_dtype(dit, "gpu", avx2) == "bfloat16"
    assert train.resolve_compute_dtype(dataclasses.replace(ap, train=dataclasses.replace(
        ap.train, compute_dtype="auto")), "gpu") == "float32"  # only the DiT's GEMMs take bf16
    assert train.resolve_compute_dtype(tiny_config(compute_dtype="float32"), "cpu", amx) == (
        "float32")
    with pytest.raises(ValueError, match="'auto'"):
        TrainConfig(compute_dtype="float16")
    # the CPU recipe asks for auto, the paper recipe (the published training) for float32
    cpu = recipes.experiment_config(recipes.bodiffusion_model(), name="t", data_root=None,
                                    budget_s=60)
    assert cpu.train.compute_dtype == "auto"
    assert recipes.experiment_config(recipes.bodiffusion_model(size="paper"), name="t",
                                     data_root=None, budget_s=60,
                                     size="paper").train.compute_dtype == "float32"

    # the compiled step is built with the resolved dtype (make_train_step's bfloat16 path
    # itself: test_bfloat16_compute_keeps_float32_master_weights)
    built = []
    monkeypatch.setattr(train, "_build_step_fns",
                        lambda loss_fn, tc, mesh: built.append(tc.compute_dtype))
    mesh = steps.make_mesh(jax.devices()[:1])
    for flags in (amx, avx2):
        monkeypatch.setattr(train.machine, "cpu_flags", lambda flags=flags: flags)
        train._cached_step_fns.cache_clear()
        train._cached_step_fns(train._step_key(tiny_config(compute_dtype="auto")), mesh)
    train._cached_step_fns.cache_clear()
    assert built == ["bfloat16", "float32"]


def test_budget_plan_measures_the_step_time_again():
    """A run whose first steps are slow: the later estimates use the steady rate, so the
    schedule ends near the budget (one early estimate would end it far too soon)."""
    tc = TrainConfig(time_budget_s=100.0, num_steps=10**6, warmup_steps=50)
    plan = train_clock.BudgetPlan(tc, 0)
    plan.start(0.0, 0)
    now, step = 0.0, 0
    first = None
    while not plan.out_of_time(now) and step < plan.total_steps:
        step += 1
        now += 0.5 if step <= 20 else 0.1  # 20 slow steps, then 10 steps/s
        if plan.wants_estimate(now, step):
            total, warm = plan.estimate(now, step)
            first = first or (total, warm)
    assert first == (20 + int(0.98 * 90 / 0.5), 20)  # the slow steps alone: 196, warm-up 1/10
    assert plan.estimates == 1 + len(train_clock.REESTIMATE_AT)
    # steady 0.1 s a step after 10 s: ~900 steps fit in the remaining 90 s
    assert 0.95 * 920 < plan.total_steps <= 920
    assert plan.warmup_steps == 20  # the warm-up stays as first fixed
    assert step == plan.total_steps  # the schedule, not the clock, ended the run
    assert now >= 0.95 * tc.time_budget_s
