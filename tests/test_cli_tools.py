"""The shared vocabulary and help of the commands, bench's list, `bodiff signal` / `fk --out`
and the up axis, GIF timing, OSC output over loopback, checkpoint metadata, train's resume
preflight and the package's declared dependencies."""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bodiff_jax.io import export, viz
from bodiff_jax.geometry import skeleton
from bodiff_jax.commands import bench, demo, fk, prepare, sample, signal, stream, train
from bodiff_jax.commands import evaluate as evaluate_cmd
from bodiff_jax.diffusion.sampler import SAMPLERS
from bodiff_jax.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
PARSERS = {
    "sample": sample.build_parser, "evaluate": evaluate_cmd.build_parser,
    "stream": stream._parser, "signal": signal.build_parser, "fk": fk._parser,
    "prepare": prepare._parser, "demo": demo.build_parser,
    "train": lambda: train._base_parser(add_help=True),
}


# ---------------------------------------------------------------------------------------------
# Vocabulary and help


@pytest.mark.parametrize("name", sorted(PARSERS))
def test_every_help_shows_defaults_and_ends_with_examples(name):
    text = PARSERS[name]().format_help()
    assert "examples:\n  bodiff " in text
    assert text.rstrip().splitlines()[-1].startswith("  bodiff")
    parser = PARSERS[name]()
    for action in parser._actions:  # every option with a real default shows it
        if (action.option_strings and action.help not in (None, argparse.SUPPRESS)
                and action.default not in (None, False, argparse.SUPPRESS)):
            line = parser._get_formatter()._expand_help(action)
            assert "default" in line.lower(), (name, action.option_strings, line)


@pytest.mark.parametrize("name", ["sample", "evaluate", "stream"])
def test_sampler_choices_come_from_one_constant(name):
    (sampler,) = [a for a in PARSERS[name]()._actions if "--sampler" in a.option_strings]
    assert tuple(sampler.choices) == SAMPLERS


def test_train_flags_are_hyphenated():
    cfg, _ = train.resolve_config(["--config", "tiny", "--train.time-budget-s", "5",
                                   "--train.num-steps", "7", "--data", "/d", "--quiet"])
    assert cfg.train.time_budget_s == 5.0 and cfg.train.num_steps == 7
    assert cfg.data.root == "/d" and cfg.train.progress_bar is False
    with pytest.raises(SystemExit):
        train.resolve_config(["--config", "tiny", "--train.num_steps", "7"])
    text = subprocess.run([sys.executable, "-m", "bodiff_jax", "train", "--help"], check=True,
                          capture_output=True, text=True, timeout=120, cwd=ROOT).stdout
    assert "--train.time-budget-s V" in text and "--train.time_budget_s V" not in text
    assert "examples:" in text


# ---------------------------------------------------------------------------------------------
# bench


def test_bench_without_a_name_lists_and_exits_2(capsys):
    assert bench.main([]) == 2
    err = capsys.readouterr().err
    assert "sampler" in err and "train_step" in err
    names = bench.available(ROOT / "benchmarks")
    assert "torch_reference" not in names and "torch_sampler_reference" not in names
    assert set(names) >= {"sampler", "dit_forward", "train_step"}


def test_bench_outside_a_checkout_says_where_the_scripts_are(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("BODIFF_BENCHMARKS", str(tmp_path / "none"))
    assert bench.main(["--list"]) == 2
    assert bench.main(["sampler"]) == 2
    assert "source checkout" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# Signals: fk --out, bodiff signal, the up axis


def _motion(frames=50, seed=3):
    from bodiff_jax.geometry.kinematics import forward_kinematics
    from bodiff_jax.geometry.rotations import axis_angle_to_matrix

    pose_aa, trans = fk.procedural_motion(frames, seed)
    local = np.asarray(axis_angle_to_matrix(jnp.asarray(pose_aa, jnp.float32)), np.float64)
    offsets = np.asarray(skeleton.default_rest_offsets(), np.float64)
    rot, pos = forward_kinematics(jnp.asarray(local), jnp.asarray(offsets),
                                  root_translation=jnp.asarray(trans))
    return local, offsets, trans, np.asarray(rot, np.float64), np.asarray(pos, np.float64)


def test_rotate_signal_is_the_signal_of_the_rotated_motion():
    from bodiff_jax.geometry.tracking import sparse_signal

    _, _, _, rot, pos = _motion()
    r = signal.Y_UP_TO_Z_UP
    direct = np.asarray(sparse_signal(jnp.asarray(np.einsum("ij,tkjl->tkil", r, rot)),
                                      jnp.asarray(pos @ r.T)))
    turned = signal.rotate_signal(np.asarray(sparse_signal(jnp.asarray(rot), jnp.asarray(pos))),
                                  r)
    np.testing.assert_allclose(turned, direct, atol=1e-5)
    assert signal.signal_up_axis(direct)[0] == 2
    assert signal.signal_up_axis(signal.rotate_signal(direct, r.T))[0] == 1
    with pytest.raises(UserError, match="along X"):
        x_up = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])  # Z -> X
        signal.to_training_frame(signal.rotate_signal(direct, x_up))


def test_fk_out_and_signal_from_bvh_agree(tmp_path, capsys):
    local, offsets, trans, _, _ = _motion(frames=61)
    assert fk.main(["--frames", "61", "--seed", "3", "--out", str(tmp_path / "fk.npy")]) == 0
    assert fk.main(["--frames", "61", "--seed", "3", "--out", str(tmp_path / "y.npy"),
                    "--frame", "smpl"]) == 0
    z_up, y_up = np.load(tmp_path / "fk.npy"), np.load(tmp_path / "y.npy")
    assert z_up.shape == (60, 54) and signal.signal_up_axis(z_up)[0] == 2
    np.testing.assert_allclose(signal.rotate_signal(y_up, signal.Y_UP_TO_Z_UP), z_up, atol=1e-6)
    # the same motion as a Y-up BVH in centimetres -> the same Z-up signal, but for where the
    # importer puts the take (feet on the floor, the first frame's pelvis above the origin):
    # positions differ by one constant translation. 2e-4: the file's 6 decimals of degrees
    # and centimetres through the retargeting's float64 fit.
    export.write_bvh(tmp_path / "m.bvh", local, offsets, trans, fps=60.0)
    assert signal.main(["--input", str(tmp_path / "m.bvh"), "--out", str(tmp_path / "b.npy")]) == 0
    b = np.load(tmp_path / "b.npy")
    np.testing.assert_allclose(b[:, :36], z_up[:, :36], atol=2e-4)  # rotations, their deltas
    np.testing.assert_allclose(b[:, 45:], z_up[:, 45:], atol=2e-4)  # position deltas
    shift = (b[:, 36:45] - z_up[:, 36:45]).reshape(-1, 3)
    assert np.ptp(shift, axis=0).max() < 2e-4
    capsys.readouterr()
    assert signal.main(["--input", str(tmp_path / "m.bvh"), "--out", str(tmp_path / "b.txt")]) == 2
    assert signal.main(["--input", str(tmp_path / "m.bvh"), "--out", str(tmp_path / "c.npy"),
                        "--joints", "head,nope,right_wrist"]) == 2
    err = capsys.readouterr().err
    assert "must end with .npy" in err and "'nope'" in err and "not a joint of the file" in err


def test_signal_resamples_a_30_fps_bvh_to_60(tmp_path):
    local, offsets, trans, _, _ = _motion(frames=61)
    export.write_bvh(tmp_path / "m30.bvh", local[::2], offsets, trans[::2], fps=30.0)
    assert signal.main(["--input", str(tmp_path / "m30.bvh"), "--out", str(tmp_path / "s.npy"),
                        "--quiet"]) == 0
    out = np.load(tmp_path / "s.npy")
    assert out.shape == (60, 54)  # 31 frames at 30 fps = 61 at 60 fps, minus frame 0
    full = signal.rotate_signal(np.asarray(fk_signal(local, offsets, trans)),
                                signal.Y_UP_TO_Z_UP)
    # positions on the even frames are the file's own (up to the importer's one constant
    # translation: floor and start); interpolated ones are close
    shift = (out[1, 36:45] - full[1, 36:45])
    np.testing.assert_allclose(out[1::2, 36:45] - shift, full[1::2, 36:45], atol=1e-4)
    # in-between frames: the importer resamples the file's own joint motion (slerp of every
    # joint's local rotation, linear translation) before retargeting, so the reference is
    # exactly that applied to the written 30 fps motion, then the Y-up -> Z-up turn
    from bodiff_jax.data.amass import to_60fps
    from bodiff_jax.geometry.geometry_np import axis_angle_to_matrix, matrix_to_axis_angle

    aa = matrix_to_axis_angle(local[::2]).reshape(31, -1)
    poses60, trans60 = to_60fps(aa, trans[::2], 30.0)
    ref = signal.rotate_signal(np.asarray(fk_signal(
        axis_angle_to_matrix(poses60.reshape(-1, 22, 3)), offsets, trans60)),
        signal.Y_UP_TO_Z_UP)
    # 2e-4: the file's 6 decimals through the retargeting's float64 fit (as above)
    np.testing.assert_allclose(out[:, 36:45] - shift, ref[:, 36:45], atol=2e-4)
    np.testing.assert_allclose(out[:, :18], ref[:, :18], atol=2e-4)
    # and the resampled motion is not the 60 fps one (the check above means something):
    # interpolating over 1/30 s misses millimetres on the in-between frames
    assert np.abs(ref[::2, 36:45] - full[::2, 36:45]).max() > 1e-3


def fk_signal(local, offsets, trans):
    from bodiff_jax.geometry.kinematics import forward_kinematics
    from bodiff_jax.geometry.tracking import sparse_signal

    rot, pos = forward_kinematics(jnp.asarray(local), jnp.asarray(offsets),
                                  root_translation=jnp.asarray(trans))
    return sparse_signal(rot, pos)


def test_signal_from_an_amass_file(tmp_path):
    pose_aa, trans = fk.procedural_motion(30, 1)
    export.write_amass_npz(tmp_path / "a.npz", pose_aa, trans, fps=60.0)
    assert signal.main(["--input", str(tmp_path / "a.npz"), "--out", str(tmp_path / "a.npy"),
                        "--quiet"]) == 0
    assert np.load(tmp_path / "a.npy").shape == (29, 54)


# ---------------------------------------------------------------------------------------------
# GIF timing


def test_gif_frame_times_are_exact(tmp_path):
    from PIL import Image

    _, _, _, _, pos = _motion(frames=60)
    path = viz.animate_skeletons([pos], ["a"], tmp_path / "a.gif", dpi=30)  # default 25 fps
    with Image.open(path) as im:
        durations = []
        for k in range(im.n_frames):
            im.seek(k)
            durations.append(im.info["duration"])
    assert durations == [40] * len(durations)  # 4 cs: 25 fps exactly
    assert len(durations) == 25  # 59/60 s of motion shown at 25 fps: frames at 0..0.96 s
    assert viz.frame_times(60, 60.0, 25.0)[:4] == [0, 2, 5, 7]  # nearest source frame in time
    with pytest.warns(UserWarning, match="shown at 33.33 fps"):
        path = viz.animate_skeletons([pos], ["a"], tmp_path / "b.gif", fps=30, dpi=30)
    with Image.open(path) as im:
        # 33.3 fps, still real time: 33 frames 30 ms apart cover the 59/60 s of motion
        assert im.info["duration"] == 30 and im.n_frames == 33


def test_matplotlib_is_optional(monkeypatch):
    code = ("import sys; import bodiff_jax.io.viz, bodiff_jax.commands.stream, "
            "bodiff_jax.inference.sequence; assert 'matplotlib' not in sys.modules, 'imported'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120, cwd=ROOT)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(UserError, match=r"bodiff-jax\[viz\]"):
        viz.require_matplotlib()


# ---------------------------------------------------------------------------------------------
# OSC


def test_osc_one_message_a_frame_over_loopback(tmp_path):
    from pythonosc.dispatcher import Dispatcher
    from pythonosc.osc_server import ThreadingOSCUDPServer

    got: list[tuple] = []
    all_six = threading.Event()

    def on_pose(address, *args):
        got.append(args)
        if len(got) >= 6:
            all_six.set()

    dispatcher = Dispatcher()
    dispatcher.map("/bodiff/pose", on_pose)
    server = ThreadingOSCUDPServer(("127.0.0.1", 0), dispatcher)
    server.timeout = 0.2
    port = server.server_address[1]
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05},
                              daemon=True)
    thread.start()
    try:
        out = tmp_path / "poses.jsonl"
        assert stream.main(["--random-tiny", "--synthetic", "--synthetic-seconds", "0.3",
                            "--max-frames", "6", "--steps", "2", "--out", str(out), "--quiet",
                            "--osc", f"127.0.0.1:{port}"]) == 0
        all_six.wait(timeout=30)  # an upper bound on a hang, not a timing assumption
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(got) == len(records) == 6
    for args, rec in zip(sorted(got, key=lambda a: a[0]), records):
        assert len(args) == 204 and args[0] == rec["frame"]
        assert isinstance(args[0], int) and isinstance(args[2], int)
        np.testing.assert_allclose(np.reshape(args[6:138], (22, 6)), rec["rot6d"], atol=2e-6)
        np.testing.assert_allclose(np.reshape(args[138:], (22, 3)), rec["positions"], atol=2e-6)


def test_osc_refuses_remote_hosts_and_bad_addresses():
    from bodiff_jax.vr.sinks import OscSender

    with pytest.raises(UserError, match="--allow-remote"):
        OscSender("8.8.8.8:9000")
    with pytest.raises(UserError, match="OSC address"):
        OscSender("127.0.0.1:9000", address="no-slash")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        sender = OscSender(f"127.0.0.1:{s.getsockname()[1]}")
        sender.close()


# ---------------------------------------------------------------------------------------------
# Checkpoint metadata and train's resume preflight


class _State(NamedTuple):
    params: dict
    opt_state: dict
    ema_params: dict
    step: jax.Array


def _save_step(workdir: Path, cfg, step=3) -> Path:
    from bodiff_jax.training.checkpoint import CheckpointStore

    state = _State({"w": jnp.ones(3)}, {"m": jnp.zeros(3)}, {"w": jnp.ones(3)},
                   jnp.asarray(step))
    store = CheckpointStore(workdir / "checkpoints")
    try:
        return store.save(step, state, cfg)
    finally:
        store.close()


def test_checkpoint_metadata_and_resume_preflight(tmp_path, capsys):
    from bodiff_jax import __version__
    from bodiff_jax.training.checkpoint import verify_step_dir
    from bodiff_jax.configs import get_config
    from bodiff_jax.provenance import git_commit

    cfg = get_config("tiny")
    step_dir = _save_step(tmp_path / "run", cfg)
    meta = json.loads((step_dir / "bodiff_meta.json").read_text())
    assert meta["version"] == __version__ and meta["step"] == 3
    assert meta["git_commit"] == git_commit() and abs(meta["saved_unix"] - time.time()) < 600
    assert verify_step_dir(step_dir) is True  # the manifest covers the metadata
    manifest = json.loads((step_dir / "bodiff_manifest.json").read_text())["files"]
    assert "bodiff_meta.json" in manifest

    assert train.check_resumable(cfg, tmp_path / "run") == step_dir
    rc = train.main(["--config", "tiny", "--workdir", str(tmp_path / "run"),
                     "--model.width", "96"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "cannot resume" in err and "model.width" in err and "Traceback" not in err
    assert not (tmp_path / "run" / "config.json").exists()  # refused before writing anything


def test_git_commit_from_a_worktree_layout_without_git(tmp_path):
    from bodiff_jax.provenance import git_commit

    sha = "0123456789abcdef0123456789abcdef01234567"
    main = tmp_path / "main" / ".git"
    (main / "worktrees" / "wt").mkdir(parents=True)
    (main / "packed-refs").write_text(f"# pack-refs\n{sha} refs/heads/feature\n")
    wt_git = main / "worktrees" / "wt"
    (wt_git / "HEAD").write_text("ref: refs/heads/feature\n")
    (wt_git / "commondir").write_text("../..\n")
    checkout = tmp_path / "wt"
    checkout.mkdir()
    (checkout / ".git").write_text(f"gitdir: {wt_git}\n")
    assert git_commit(checkout) == sha
    (main / "HEAD").write_text(sha[::-1] + "\n")  # detached: a raw (reversed, still hex) sha
    assert git_commit(tmp_path / "main") == sha[::-1]
    assert git_commit(tmp_path) is None


# ---------------------------------------------------------------------------------------------
# Packaging


def test_declared_dependencies_match_the_imports():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = " ".join(meta["dependencies"])
    extras = meta["optional-dependencies"]
    assert "tyro" not in core and "matplotlib" not in core and "etils" in core
    assert {"cuda", "viz", "torch", "tensorboard", "osc", "lsl"} <= set(extras)
    assert any(r.startswith("jax[cuda12]") for r in extras["cuda"])
    assert {r.split(">")[0].split("<")[0] for r in extras["tensorboard"]} == {
        "tensorboard", "tensorboardX"}
    sources = "\n".join(p.read_text() for p in (ROOT / "bodiff_jax").rglob("*.py"))
    assert "import tyro" not in sources and "from etils import" in sources


def test_lsl_one_sample_a_frame(tmp_path):
    import pylsl  # the lsl extra, also in the test extra

    from bodiff_jax.vr.sinks import LslSender, lsl_channel_labels

    name = f"bodiff-test-{time.monotonic_ns()}"
    assert len(lsl_channel_labels("6d")) == 204 and len(lsl_channel_labels("aa")) == 138
    holder: dict = {}
    opened, finished = threading.Event(), threading.Event()

    def receive():  # resolve, then read 4 samples, until the sender has finished
        streams = pylsl.resolve_byprop("name", name, timeout=15)
        if not streams:
            return
        inlet = pylsl.StreamInlet(streams[0], max_buflen=10)
        inlet.open_stream(timeout=10)
        opened.set()
        got = []
        while len(got) < 4:  # no clock: a loaded machine only makes this slower
            sample, _ = inlet.pull_sample(timeout=0.5 if not finished.is_set() else 10.0)
            if sample is not None:
                got.append(sample)
            elif finished.is_set():  # the sender is done and nothing more arrived
                break
        holder["got"] = got

    out = tmp_path / "p.jsonl"
    original = LslSender.__init__

    def init_then_wait(self, *a, **k):  # start the stream only once the inlet is connected
        original(self, *a, **k)
        thread.start()
        opened.wait(timeout=30)  # the inlet's data connection is up (an upper bound on a hang)
        # the outlet must see the inlet too before the first push (else that sample is lost
        # under load: seen as 3 of 4 at a load average of 3-8)
        self._outlet.wait_for_consumers(timeout=30)

    thread = threading.Thread(target=receive, daemon=True)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(LslSender, "__init__", init_then_wait)
        assert stream.main(["--random-tiny", "--synthetic", "--synthetic-seconds", "0.3",
                            "--max-frames", "4", "--steps", "2", "--out", str(out), "--quiet",
                            "--lsl", name, "--rotations", "aa"]) == 0
    finished.set()
    thread.join(timeout=60)
    records = [json.loads(line) for line in out.read_text().splitlines()]
    got = holder.get("got", [])
    assert len(got) == 4, holder.keys()
    for values, rec in zip(got, records):
        assert len(values) == 138 and values[0] == rec["frame"]
        np.testing.assert_allclose(np.reshape(values[6:72], (22, 3)), rec["rot_aa"], atol=2e-6)
