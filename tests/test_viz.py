"""Skeleton animations and plots: files are written, readable, with the expected frames."""

import os

import numpy as np
import pytest
from PIL import Image

from bodiff_jax.io import viz
from bodiff_jax.geometry.geometry_np import detect_up_axis
from bodiff_jax.geometry.skeleton import SMPL_PARENTS, default_rest_offsets, rest_joints_from_offsets


def walking(t=12, z_up=True):
    """(T, 22, 3): the rest skeleton standing on the ground, sliding forward and waving."""
    rest = np.asarray(rest_joints_from_offsets(default_rest_offsets(), SMPL_PARENTS))
    rest = rest - rest[:, 1].min() * np.array([0, 1, 0])  # feet near y = 0 (Y-up)
    time = np.arange(t)[:, None] / 60.0
    pos = np.repeat(rest[None], t, axis=0)
    pos[:, :, 2] += 1.0 * time  # walk along +Z (forward) at 1 m/s
    pos[:, 20, 1] += 0.3 * np.sin(2 * np.pi * 2 * time[:, 0])  # wave the left hand
    if z_up:
        pos = pos[..., [0, 2, 1]] * np.array([1, -1, 1])  # Y-up -> Z-up: (x, y, z) -> (x, -z, y)
    return pos


def test_detect_up_axis():
    assert detect_up_axis(walking(z_up=True)) == (2, 1.0)
    assert detect_up_axis(walking(z_up=False)) == (1, 1.0)
    assert detect_up_axis(-walking(z_up=False)) == (1, -1.0)


def test_gif_has_the_expected_frames(tmp_path):
    a = walking(t=12)
    b = a + np.array([0.05, 0, 0])
    path = viz.animate_skeletons([a, b], ["GT", "pred"], tmp_path / "anim.gif", fps=20, dpi=40)
    assert path.endswith("anim.gif")
    with Image.open(path) as im:
        assert im.format == "GIF"
        assert im.n_frames == 4  # 12 frames at 60 fps shown at 20 fps: every third frame
        assert im.size[0] > im.size[1]  # two panels side by side
    assert os.listdir(tmp_path) == ["anim.gif"]  # no temporary left behind


def test_gif_max_frames_and_y_up(tmp_path):
    path = viz.animate_skeletons(
        [walking(t=10, z_up=False)],
        None,
        tmp_path / "a.gif",
        fps=60,
        max_frames=3,
        up_axis="y",
        dpi=40,
    )
    with Image.open(path) as im:
        assert im.n_frames == 3


def test_animation_errors(tmp_path):
    a = walking(t=4)
    with pytest.raises(ValueError, match=".gif or .mp4"):
        viz.animate_skeletons([a], ["x"], tmp_path / "a.avi")
    with pytest.raises(ValueError, match=r"\(T, 22, 3\)"):
        viz.animate_skeletons([a[:, :20]], ["x"], tmp_path / "a.gif")
    with pytest.raises(ValueError, match="labels"):
        viz.animate_skeletons([a, a], ["x"], tmp_path / "a.gif")
    with pytest.raises(ValueError, match="up_axis"):
        viz.animate_skeletons([a], ["x"], tmp_path / "a.gif", up_axis="w")
    with pytest.MonkeyPatch.context() as mp:  # no ffmpeg anywhere: a clear error, no file
        mp.setattr(viz, "ffmpeg_path", lambda: None)
        with pytest.raises(ValueError, match="ffmpeg"):
            viz.animate_skeletons([a], ["x"], tmp_path / "a.mp4")
    assert os.listdir(tmp_path) == []


def test_mp4_has_the_expected_frames(tmp_path):
    import imageio_ffmpeg  # in the test extra (and viz): the ffmpeg binary

    assert viz.ffmpeg_path() is not None
    path = viz.animate_skeletons([walking(t=12)], ["GT"], tmp_path / "anim.mp4", fps=20, dpi=40)
    assert path.endswith("anim.mp4")
    with open(path, "rb") as f:
        assert f.read(12)[4:8] == b"ftyp"  # an ISO-BMFF (MP4) container
    frames, _ = imageio_ffmpeg.count_frames_and_secs(path)
    assert frames == 4  # 12 frames at 60 fps shown at 20 fps: every third frame
    assert os.listdir(tmp_path) == ["anim.mp4"]  # no temporary left behind


def test_save_frame_png(tmp_path):
    a = walking(t=5)
    path = viz.save_frame_png(
        [a, a, a], ["GT", "BoDiffusion", "AvatarPoser"], tmp_path / "frame.png", frame=2, dpi=40
    )
    with Image.open(path) as im:
        assert im.format == "PNG"
    with pytest.raises(ValueError, match="out of range"):
        viz.save_frame_png([a], None, tmp_path / "f.png", frame=5)


def test_plot_per_joint_error(tmp_path):
    rng = np.random.default_rng(0)
    errors = {"BoDiffusion": rng.uniform(0, 5, 22), "AvatarPoser": rng.uniform(0, 8, 22)}
    path = viz.plot_per_joint_error(errors, tmp_path / "err.png")
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size[0] > 400
    with pytest.raises(ValueError, match=r"\(22,\)"):
        viz.plot_per_joint_error({"x": np.zeros(21)}, tmp_path / "bad.png")
    assert not (tmp_path / "bad.png").exists()
