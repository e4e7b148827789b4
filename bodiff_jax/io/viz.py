"""Skeleton animations (GIF, MP4) and error plots with matplotlib (the `viz` extra).

No pyplot: every figure is a ``matplotlib.figure.Figure`` on its own Agg canvas, so importing
or calling this module never changes the global backend and works without a display.
matplotlib is imported on first use: without it (`pip install 'bodiff-jax[viz]'`) every
function here raises a UserError naming the extra. GIFs are written with Pillow; a GIF frame
lasts a whole number of centiseconds, so the animation rate is one whose frame time is whole
centiseconds (25 fps by default; `gif_fps` gives the rate a request becomes). MP4 needs an
``ffmpeg`` executable: on PATH, or the one of the ``imageio-ffmpeg`` wheel (viz extra). Every file is written to a temporary name in the same directory and moved into
place, so a crash never leaves a half-written GIF.

Axes: AMASS motions live in a Z-up world, SMPL's rest frame is Y-up. ``up_axis="auto"`` picks
the axis along which the head sits above the ankles (sign included); the plot always shows that
axis as vertical.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

from bodiff_jax.io import fileio
from bodiff_jax.geometry import geometry_np
from bodiff_jax.errors import UserError
from bodiff_jax.geometry.skeleton import (
    JOINT_NAMES,
    NUM_JOINTS,
    PELVIS,
    SMPL_PARENTS,
    TRACKED_JOINTS,
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure

_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}
DEFAULT_FPS = 25.0  # 4 cs a frame: exact in a GIF (30 fps would play at 33.3)


def require_matplotlib():
    """The matplotlib module, or a UserError naming the extra that installs it."""
    try:
        import matplotlib
    except ImportError:
        raise UserError("animations and plots need matplotlib: pip install 'bodiff-jax[viz]'"
                        ) from None
    return matplotlib


def _mpl():
    """(Figure, FigureCanvasAgg, Line3DCollection), imported on first use."""
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    return Figure, FigureCanvasAgg, Line3DCollection


def gif_fps(fps: float) -> tuple[float, int]:
    """(real frame rate, frame time in centiseconds) of a GIF asked for at `fps`: GIF delays
    are whole 1/100 s, so the frame time is the nearest whole centisecond (at least 2: viewers
    play shorter delays at 10 cs) and the rate 100 / centiseconds. 25 and 50 fps are exact;
    30 fps becomes 3 cs = 33.3 fps."""
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    cs = max(2, round(100.0 / fps))
    return 100.0 / cs, cs


def frame_times(num_source: int, source_fps: float, fps: float) -> list[int]:
    """Source frame indices shown at `fps`: frame k shows the source frame nearest to time
    k / fps, so the animation plays in real time whatever the ratio of the rates."""
    if not (fps > 0 and source_fps > 0):
        raise ValueError(f"fps and source_fps must be positive, got {fps}, {source_fps}")
    count = int(np.floor((num_source - 1) * fps / source_fps + 1e-9)) + 1
    idx = np.round(np.arange(count) * (source_fps / fps)).astype(int)
    return [int(i) for i in np.minimum(idx, num_source - 1)]


def ffmpeg_path() -> str | None:
    """ffmpeg on PATH, else the imageio-ffmpeg wheel's binary, else None."""
    import shutil

    found = shutil.which("ffmpeg")
    if found:
        return found
    try:
        import imageio_ffmpeg
    except ImportError:
        return None
    try:
        return imageio_ffmpeg.get_ffmpeg_exe()
    except (RuntimeError, OSError):
        return None
_COLORS = ("#333333", "#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e")


# ----------------------------------------------------------------------------- helpers


def _check_sequences(sequences, labels) -> list[np.ndarray]:
    seqs = [np.asarray(s, np.float64) for s in sequences]
    if not seqs:
        raise ValueError("no sequences to draw")
    for i, s in enumerate(seqs):
        if s.ndim != 3 or s.shape[1:] != (NUM_JOINTS, 3):
            raise ValueError(f"sequence {i}: expected (T, {NUM_JOINTS}, 3), got {s.shape}")
        if s.shape[0] < 1:
            raise ValueError(f"sequence {i}: no frames")
        if not np.all(np.isfinite(s)):
            raise ValueError(f"sequence {i}: contains NaN or inf")
    if labels is not None and len(labels) != len(seqs):
        raise ValueError(f"{len(labels)} labels for {len(seqs)} sequences")
    return seqs


def _resolve_up(sequences: list[np.ndarray], up_axis: str) -> tuple[int, float]:
    up_axis = up_axis.lower()
    if up_axis == "auto":
        return geometry_np.detect_up_axis(sequences[0])
    sign = -1.0 if up_axis.startswith("-") else 1.0
    name = up_axis.lstrip("+-")
    if name not in _AXIS_INDEX:
        raise ValueError(
            f"up_axis must be 'auto', 'x', 'y', 'z' (optionally signed), got {up_axis!r}"
        )
    return _AXIS_INDEX[name], sign


def _to_plot_frame(p: np.ndarray, up: int, sign: float) -> np.ndarray:
    """Permute (cyclically, so handedness is kept) so that the up axis is the plot's z."""
    a, b = (up + 1) % 3, (up + 2) % 3
    out = p[..., [a, b, up]].copy()
    if sign < 0:  # flip z and x together: still a rotation
        out[..., 2] *= -1
        out[..., 0] *= -1
    return out


class _Scene:
    """Side-by-side 3D panels sharing limits; update(frame) moves every skeleton."""

    def __init__(
        self, sequences, labels, *, up_axis, marked_joints, parents, follow, panel_size, dpi, title
    ):
        seqs = _check_sequences(sequences, labels)
        up, sign = _resolve_up(seqs, up_axis)
        self.seqs = [_to_plot_frame(s, up, sign) for s in seqs]
        self.labels = list(labels) if labels is not None else [f"#{i}" for i in range(len(seqs))]
        self.parents = tuple(parents)
        self.marked = tuple(marked_joints)
        self.title = title
        self.num_frames = max(s.shape[0] for s in self.seqs)
        self._bone_index = np.array([(p, j) for j, p in enumerate(self.parents) if p >= 0])

        allp = np.concatenate([s.reshape(-1, 3) for s in self.seqs], axis=0)
        rel = np.concatenate(
            [(s - s[:, PELVIS : PELVIS + 1]).reshape(-1, 3) for s in self.seqs], axis=0
        )
        body_half = max(0.9, 1.1 * float(np.abs(rel[:, :2]).max()))
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        traj_half = float((hi[:2] - lo[:2]).max()) / 2 + 0.2
        self.follow = traj_half > 1.5 * body_half if follow is None else bool(follow)
        self.half = body_half if self.follow else max(body_half, traj_half)
        self.center = 0.5 * (lo[:2] + hi[:2])
        self.zmin = float(lo[2]) - 0.05
        self.side = max(2.0 * self.half, float(hi[2] - lo[2]) + 0.1)
        self.half = self.side / 2

        n = len(self.seqs)
        Figure, FigureCanvasAgg, Line3DCollection = _mpl()
        self._lines_cls = Line3DCollection
        self.fig = Figure(figsize=(panel_size[0] * n, panel_size[1]), dpi=dpi)
        FigureCanvasAgg(self.fig)
        self.axes, self.bones, self.markers, self.floors = [], [], [], []
        for i, label in enumerate(self.labels):
            ax = self.fig.add_subplot(1, n, i + 1, projection="3d")
            ax.set_box_aspect((1, 1, 1), zoom=1.25)
            ax.set_title(str(label), fontsize=10)
            ax.set_axis_off()  # panes, ticks and 3D grid cost most of the drawing time
            ax.view_init(elev=15, azim=-60)
            self.floors.append(self._floor(ax))
            color = _COLORS[i % len(_COLORS)]
            lines = Line3DCollection([], colors=color, linewidths=2.0)  # all bones, one artist
            ax.add_collection3d(lines, autolim=False)
            (mk,) = ax.plot(
                [],
                [],
                [],
                linestyle="",
                marker="o",
                markersize=6,
                color="#e6550d",
                markeredgecolor="k",
            )
            self.axes.append(ax)
            self.bones.append(lines)
            self.markers.append(mk)
        self.caption = self.fig.suptitle("", fontsize=9)
        self.fig.subplots_adjust(left=0.0, right=1.0, bottom=0.0, top=0.88, wspace=0.0)

    def _floor(self, ax):
        floor = self._lines_cls([], colors="#bbbbbb", linewidths=0.6)
        ax.add_collection3d(floor, autolim=False)
        return floor

    def _place_floor(self, floor, ref, lines: int = 5) -> None:
        """A square grid on the ground plane (the lowest joint), centred on ``ref``."""
        ticks = np.linspace(-self.half, self.half, lines)
        z = self.zmin + 0.05
        segs = [
            [(ref[0] + v, ref[1] - self.half, z), (ref[0] + v, ref[1] + self.half, z)]
            for v in ticks
        ]
        segs += [
            [(ref[0] - self.half, ref[1] + v, z), (ref[0] + self.half, ref[1] + v, z)]
            for v in ticks
        ]
        floor.set_segments(segs)

    def update(self, frame: int) -> None:
        if self.follow:
            ref = self.seqs[0][min(frame, self.seqs[0].shape[0] - 1), PELVIS, :2]
        else:
            ref = self.center
        for ax, lines, mk, floor, seq in zip(
            self.axes, self.bones, self.markers, self.floors, self.seqs
        ):
            self._place_floor(floor, ref)
            p = seq[min(frame, seq.shape[0] - 1)]  # (22, 3); shorter sequences hold still
            lines.set_segments(p[self._bone_index])  # (bones, 2, 3)
            if self.marked:
                m = p[list(self.marked)]
                mk.set_data_3d(m[:, 0], m[:, 1], m[:, 2])
            ax.set_xlim(ref[0] - self.half, ref[0] + self.half)
            ax.set_ylim(ref[1] - self.half, ref[1] + self.half)
            ax.set_zlim(self.zmin, self.zmin + self.side)
        text = f"frame {frame}"
        self.caption.set_text(f"{self.title}   {text}" if self.title else text)


# ----------------------------------------------------------------------------- public API


def animate_skeletons(
    sequences: Sequence[np.ndarray],
    labels: Sequence[str] | None,
    path: str | os.PathLike,
    *,
    fps: float = DEFAULT_FPS,
    source_fps: float = 60.0,
    marked_joints: Sequence[int] = TRACKED_JOINTS,
    up_axis: str = "auto",
    max_frames: int | None = None,
    parents: Sequence[int] = SMPL_PARENTS,
    follow: bool | None = None,
    panel_size: tuple[float, float] = (3.2, 3.6),
    dpi: int = 80,
    title: str | None = None,
) -> str:
    """Animate skeletons side by side, one panel each, and write a GIF or an MP4.

    Args:
      sequences: list of (T_i, 22, 3) joint positions in metres (shorter ones hold their last
        frame).
      labels: a title per panel (None: "#0", "#1", ...).
      path: output; ``.gif`` (Pillow) or ``.mp4`` (needs ffmpeg).
      fps: frame rate asked for. A GIF frame lasts whole centiseconds (`gif_fps`): 25 fps
        (the default) and 50 fps are exact, 30 fps becomes 33.3 fps (a warning states it).
        Frame k shows the ``source_fps`` frame nearest to time k / rate (`frame_times`), so
        the animation plays in real time. MP4 uses `fps` as given.
      marked_joints: joints drawn as markers (default: the tracked head and wrists).
      up_axis: "auto", "x", "y", "z" or with a sign ("-y"); see the module docstring.
      max_frames: cap on the number of animation frames (after subsampling).
      follow: keep the camera on the first sequence's pelvis (None: only when the motion
        travels further than the body is wide).
      panel_size: inches per panel; dpi: pixels per inch.

    Returns:
      the path written.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".gif", ".mp4"):
        raise ValueError(f"animation path must end with .gif or .mp4, got {path!r}")
    require_matplotlib()
    ffmpeg = ffmpeg_path() if ext == ".mp4" else None
    if ext == ".mp4" and ffmpeg is None:
        raise UserError(
            f"cannot write {path}: MP4 needs ffmpeg (not on PATH): install ffmpeg, or "
            "pip install 'bodiff-jax[viz]' (imageio-ffmpeg), or write a .gif instead"
        )
    if not (fps > 0 and source_fps > 0):
        raise ValueError(f"fps and source_fps must be positive, got {fps}, {source_fps}")
    out_fps, centis = gif_fps(fps) if ext == ".gif" else (float(fps), 0)
    if ext == ".gif" and abs(out_fps - fps) > 1e-6:
        import warnings

        warnings.warn(f"{path}: a GIF frame lasts whole centiseconds: {fps:.4g} fps is shown "
                      f"at {out_fps:.4g} fps ({centis} cs a frame); 25 or 50 fps are exact",
                      stacklevel=2)
    scene = _Scene(
        sequences,
        labels,
        up_axis=up_axis,
        marked_joints=marked_joints,
        parents=parents,
        follow=follow,
        panel_size=panel_size,
        dpi=dpi,
        title=title,
    )
    frames = frame_times(scene.num_frames, source_fps, out_fps)
    if max_frames is not None:
        if max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {max_frames}")
        frames = frames[:max_frames]
    with fileio.atomic_path(path, suffix=ext) as tmp:
        if ext == ".gif":
            _write_gif(scene, frames, str(tmp), centis)
        else:
            import matplotlib
            from matplotlib.animation import FFMpegWriter

            matplotlib.rcParams["animation.ffmpeg_path"] = ffmpeg
            writer = FFMpegWriter(fps=out_fps)
            with writer.saving(scene.fig, str(tmp), dpi):
                for f in frames:
                    scene.update(f)
                    writer.grab_frame()
    return path


def _write_gif(scene: _Scene, frames: Sequence[int], path: str, centis: int) -> None:
    """Render frames on the Agg canvas and write them with Pillow, all frames mapped to the
    first frame's 128-colour palette (fast octree + nearest colour: ~10x faster than
    matplotlib's PillowWriter, which median-cuts every frame, and no palette flicker)."""
    from PIL import Image

    canvas = scene.fig.canvas
    images: list[Image.Image] = []
    palette = None
    for f in frames:
        scene.update(f)
        canvas.draw()
        rgb = Image.fromarray(np.asarray(canvas.buffer_rgba())[..., :3])
        if palette is None:
            palette = rgb.quantize(128, method=Image.Quantize.FASTOCTREE)
        images.append(rgb.quantize(palette=palette, dither=Image.Dither.NONE))
    images[0].save(
        path,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=10 * centis,  # ms, a multiple of 10: stored exactly
        loop=0,
    )


def save_frame_png(
    sequences: Sequence[np.ndarray],
    labels: Sequence[str] | None,
    path: str | os.PathLike,
    frame: int = 0,
    *,
    marked_joints: Sequence[int] = TRACKED_JOINTS,
    up_axis: str = "auto",
    parents: Sequence[int] = SMPL_PARENTS,
    follow: bool | None = None,
    panel_size: tuple[float, float] = (3.2, 3.6),
    dpi: int = 100,
    title: str | None = None,
) -> str:
    """One frame of :func:`animate_skeletons` as a still image (PNG, or any format matplotlib
    knows from the extension). Returns the path written."""
    path = os.fspath(path)
    scene = _Scene(
        sequences,
        labels,
        up_axis=up_axis,
        marked_joints=marked_joints,
        parents=parents,
        follow=follow,
        panel_size=panel_size,
        dpi=dpi,
        title=title,
    )
    if not 0 <= frame < scene.num_frames:
        raise ValueError(f"frame {frame} out of range: the sequences have {scene.num_frames}")
    scene.update(frame)
    _save_figure(scene.fig, path)
    return path


def _save_figure(fig: Figure, path: str) -> None:
    ext = os.path.splitext(path)[1].lstrip(".").lower() or "png"
    with fileio.atomic_path(path) as tmp:
        fig.savefig(str(tmp), format=ext)


def plot_per_joint_error(
    errors: Mapping[str, np.ndarray],
    path: str | os.PathLike,
    *,
    joint_names: Sequence[str] = JOINT_NAMES,
    title: str | None = "Per-joint position error",
    ylabel: str = "mean position error [cm]",
    highlight: Sequence[int] = TRACKED_JOINTS,
) -> str:
    """Grouped bar chart of per-joint errors, one bar group per joint, one colour per label.

    Args:
      errors: label -> (J,) errors (e.g. metrics.per_joint_position_error_cm), in cm.
      path: output image (.png, .pdf, .svg ...).
      highlight: joints whose names are marked with '*' (default: the tracked ones).

    Returns:
      the path written.
    """
    path = os.fspath(path)
    if not errors:
        raise ValueError("plot_per_joint_error: no errors to plot")
    num = len(joint_names)
    arrays = {}
    for label, e in errors.items():
        a = np.asarray(e, np.float64)
        if a.shape != (num,):
            raise ValueError(f"errors[{label!r}]: expected ({num},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"errors[{label!r}]: contains NaN or inf")
        arrays[label] = a
    Figure, FigureCanvasAgg, _ = _mpl()
    fig = Figure(figsize=(max(8.0, 0.45 * num + 2), 4.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / len(arrays)
    x = np.arange(num)
    for i, (label, a) in enumerate(arrays.items()):
        ax.bar(
            x + (i - (len(arrays) - 1) / 2) * width,
            a,
            width,
            label=str(label),
            color=_COLORS[i % len(_COLORS)],
        )
    names = [n + ("*" if j in set(highlight) else "") for j, n in enumerate(joint_names)]
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=60, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_xlim(-0.6, num - 0.4)
    if title:
        ax.set_title(title + ("  (* tracked)" if highlight else ""))
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    _save_figure(fig, path)
    return path
