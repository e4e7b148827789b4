"""What the `bodiff` commands share: the help formatter, the parent parsers of the common
options (one vocabulary), the checkpoint resolver and the preflight checks.

The vocabulary:

    --checkpoint PATH   a training workdir, a step folder, or official weights (.pt / .npz)
    --no-ema            the raw parameters instead of the EMA ones
    --quiet             no progress output
    --data DIR          a prepared data directory (`bodiff prepare --out`)
    --gif PATH          an animation (.gif, or .mp4 with ffmpeg)
    --gif-frames N      animation frames at most
    --up AXIS           an up axis: auto, x, y, z, -x, -y or -z
    --input FILE        the file a command reads
    --steps / --sampler / --stride / --seed   the sampling settings (sampler names: SAMPLERS)
"""

from __future__ import annotations

import argparse
import os
import sys
import textwrap
from pathlib import Path
from typing import Any, NamedTuple

from bodiff_jax.inference import smoothing

# The sampler names, from the one place that defines them.
from bodiff_jax.diffusion.sampler import SAMPLERS
from bodiff_jax.errors import UserError

WEIGHT_SUFFIXES = (".pt", ".pth", ".bin", ".ckpt", ".npz")
CHECKPOINT_HELP = ("a training workdir, its checkpoints/ folder, one step folder, or official "
                   "BoDiffusion weights (.pt with the torch extra, or an .npz of the state dict)")


# ---------------------------------------------------------------------------------------------
# Running a command

DEBUG = False  # set by the `bodiff` dispatcher for --debug: user errors are then re-raised


def run_command(prog: str, fn, argv) -> int:
    """fn(argv) with a UserError turned into one line on stderr and exit status 2 (re-raised
    under --debug), so that `commands.X.main(argv)` behaves as `bodiff X` does."""
    try:
        return fn(argv)
    except UserError as err:
        if DEBUG:
            raise
        print(f"{prog}: error: {one_line(err)}", file=sys.stderr)
        return 2


def messenger(prog: str, quiet: bool):
    """say(msg): one "prog: msg" line on stderr, or nothing under --quiet."""
    if quiet:
        return lambda msg: None
    return lambda msg: print(f"{prog}: {msg}", file=sys.stderr, flush=True)


def one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return text if len(text) <= 2000 else text[:1997] + "..."


# ---------------------------------------------------------------------------------------------
# Help


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Raw description / epilog (examples keep their layout) and every option's default shown,
    except where there is nothing to show (None, a flag's False) or the help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if ("%(default)" in text or "default" in text.lower() or default is None
                or default is argparse.SUPPRESS or isinstance(default, bool)
                or not action.option_strings):
            return text
        return text + " (default: %(default)s)"


def make_parser(prog: str, description: str, examples: str, *,
                parents: tuple[argparse.ArgumentParser, ...] = (), notes: str = "",
                add_help: bool = True) -> argparse.ArgumentParser:
    """A command's parser: its description, the shared options of `parents`, and an epilog of
    `notes` followed by an "examples:" block."""
    epilog = ""
    if notes.strip():
        epilog += textwrap.dedent(notes).strip() + "\n\n"
    epilog += "examples:\n" + textwrap.indent(textwrap.dedent(examples).strip(), "  ")
    return argparse.ArgumentParser(prog=prog, description=description, epilog=epilog,
                                   formatter_class=HelpFormatter, parents=list(parents),
                                   add_help=add_help)


def split_doc(doc: str) -> tuple[str, str, str]:
    """(first paragraph, the indented example lines, the other paragraphs) of a module
    docstring laid out as: summary, an indented block of example commands, notes."""
    paras = textwrap.dedent(doc).strip().split("\n\n")
    first, examples, notes = paras[0].replace("\n", " "), [], []
    if first.startswith("`bodiff ") and "`: " in first:
        first = first.split("`: ", 1)[1]
        first = first[:1].upper() + first[1:]
    for para in paras[1:]:
        (examples if para.startswith("    ") else notes).append(para)
    return first, "\n".join(examples), "\n\n".join(notes)


# ---------------------------------------------------------------------------------------------
# Parent parsers


def checkpoint_options(*, required: bool = True, title: str = "model"
                       ) -> argparse.ArgumentParser:
    """--checkpoint PATH and --no-ema."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group(title)
    g.add_argument("--checkpoint", required=required, metavar="PATH", help=CHECKPOINT_HELP)
    g.add_argument("--no-ema", action="store_true",
                   help="use the raw parameters instead of the EMA ones (training checkpoints)")
    return p


def sampling_options(*, steps: int | None = 50, stride: bool = True) -> argparse.ArgumentParser:
    """--steps, --sampler, --stride (offline only), --seed (the official test script's
    settings by default; steps None: the model's default, see `default_steps`)."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("sampling")
    g.add_argument("--steps", type=int, default=steps, metavar="N",
                   help="respaced diffusion steps" + (
                       "" if steps is not None else " (default: the checkpoint's measured "
                       "default, `bodiff evaluate --measure-steps`; else 50, and 50 for "
                       "official weights)"))
    g.add_argument("--sampler", choices=SAMPLERS, default=SAMPLERS[0],
                   help="reverse process: official (ancestral posterior mean, the official "
                        "test script's), ddim, ddpm, dpmpp2m (DPM-Solver++(2M): "
                        "second order, deterministic)")
    if stride:
        g.add_argument("--stride", type=int, default=None, metavar="N",
                       help="frames between window starts (default 20 at W = 41, else W // 2)")
    g.add_argument("--seed", type=int, default=0, help="sampling seed")
    g.add_argument("--fit-trackers", choices=("auto", "on", "off"), default="auto",
                   help="after sampling, put the wrists on the tracked controllers and the head "
                        "and wrists at the tracked orientations (bodiff_jax.inference.tracker_fit); auto: "
                        "on for diffusion models trained here, off for official weights (the "
                        "official test script's output) and regressors")
    if stride:  # offline only: the filter is centred (non-causal)
        g.add_argument("--smooth", default="auto", metavar="SIGMA",
                       help="before the tracker fit, a Gaussian filter over frames of width "
                            "SIGMA frames (0 = off; bodiff_jax.inference.smoothing); auto: 1 for "
                            "diffusion models trained here, 0 otherwise (default: %(default)s)")
    return p


def default_steps(steps: int | None, model) -> int:
    """--steps, or when not given the resolved model's default: the steps recorded with a
    training checkpoint by `sampling_steps.measure_default_steps`, else the official 50."""
    if steps is not None:
        return steps
    from bodiff_jax.evaluation.sampling_steps import default_steps_for

    return default_steps_for(model.source, model.kind)


def fit_trackers_for(choice: str, model) -> bool:
    """--fit-trackers auto|on|off for a resolved model (see sampling_options)."""
    if choice != "auto":
        return choice == "on"
    from bodiff_jax import models

    return model.kind != "official" and models.is_denoiser(model.config.model)


DEFAULT_SMOOTH_SIGMA = smoothing.DEFAULT_SIGMA  # frames (measured in bodiff_jax.inference.smoothing)


def smooth_sigma_for(choice: str, model) -> float:
    """--smooth auto|SIGMA for a resolved model (see sampling_options): the filter width in
    frames; auto follows the --fit-trackers auto rule (diffusion models trained here)."""
    if choice == "auto":
        return DEFAULT_SMOOTH_SIGMA if fit_trackers_for("auto", model) else 0.0
    try:
        sigma = float(choice)
    except ValueError:
        raise UserError(f"--smooth must be 'auto' or a number of frames >= 0, got {choice!r}"
                        ) from None
    if not (sigma >= 0 and sigma < float("inf")):
        raise UserError(f"--smooth must be 'auto' or a number of frames >= 0, got {choice!r}")
    return sigma


UP_AXES = ("auto", "x", "y", "z", "-x", "-y", "-z")


def add_up_option(parser, what: str, *, auto: bool = True) -> None:
    """--up auto|x|y|z|-x|-y|-z: `what` the axis is (auto: detected, said on stderr)."""
    choices = UP_AXES if auto else UP_AXES[1:]
    parser.add_argument("--up", choices=choices, default="auto" if auto else None,
                        metavar="AXIS",
                        help=f"{what}: {', '.join(choices)}"
                             + (" (default auto: detected and said)" if auto else ""))


def progress_options() -> argparse.ArgumentParser:
    """--quiet."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def gif_options(*, frames: int) -> argparse.ArgumentParser:
    """--gif PATH, --gif-frames N."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("animation")
    g.add_argument("--gif", default=None, metavar="PATH",
                   help="also write a skeleton animation: .gif, or .mp4 (ffmpeg on PATH or the "
                        "viz extra's imageio-ffmpeg)")
    g.add_argument("--gif-frames", type=int, default=frames, metavar="N",
                   help="animation frames at most (at 25 fps)")
    return p


def data_options(*, help_default: str) -> argparse.ArgumentParser:
    """--data DIR."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--data", default=None, metavar="DIR",
                   help=f"prepared data directory (`bodiff prepare --out`); {help_default}")
    return p


# ---------------------------------------------------------------------------------------------
# Value checks


def positive(name: str, value, *, allow_none: bool = True, minimum: int = 1) -> None:
    if value is None and allow_none:
        return
    if value is None or value < minimum:
        raise UserError(f"{name} must be >= {minimum}, got {value}")


# ---------------------------------------------------------------------------------------------
# The checkpoint resolver (sample, evaluate, stream)


class Model(NamedTuple):
    """A model ready to sample: params, its ExperimentConfig, where it came from."""

    params: Any
    config: Any
    source: Path
    kind: str  # "training" (an Orbax step folder) or "official" (a state-dict file)

    def describe(self) -> str:
        if self.kind == "official":
            return f"official weights {self.source}"
        return str(self.source)


def resolve_model(path: str | os.PathLike, *, use_ema: bool = True,
                  say=lambda msg: None) -> Model:
    """Loads `--checkpoint PATH` whatever it is: official weights (a `.pt` / `.pth` state dict,
    needs torch; or an `.npz` of it), a training workdir, its checkpoints/ folder or one step
    folder. Every failure the user can fix raises UserError naming the path."""
    from bodiff_jax.training import checkpoint as ckpt_lib

    path = Path(path).expanduser()
    if not path.exists():
        raise UserError(f"--checkpoint {path}: no such file or directory ({CHECKPOINT_HELP})")
    if path.is_file():
        if path.suffix.lower() not in WEIGHT_SUFFIXES:
            raise UserError(f"--checkpoint {path}: a file, but not weights (.pt, .pth or .npz); "
                            "a training checkpoint is a folder")
        from bodiff_jax.io import convert

        try:
            params, experiment = convert.load_official_experiment(path)
        except UserError as err:
            raise UserError(f"--checkpoint {path}: {err}") from err
        if not use_ema:
            say("--no-ema ignored: an official weights file holds one set of parameters")
        return Model(params, experiment, path, "official")
    from bodiff_jax.evaluation import evaluate as E

    try:
        step_dir = ckpt_lib.find_checkpoint_dir(path)
        params, cfg, step_dir = E.load_model(path, use_ema=use_ema)
    except FileNotFoundError as err:
        raise UserError(f"--checkpoint {path}: no committed checkpoint step found (expected "
                        f"{CHECKPOINT_HELP})") from err
    except (ckpt_lib.CheckpointMismatchError, ckpt_lib.CorruptCheckpointError) as err:
        raise UserError(f"--checkpoint {path}: {err}") from err
    return Model(params, cfg, Path(step_dir), "training")


# ---------------------------------------------------------------------------------------------
# Preflight: what would fail after minutes of work is checked before it starts


def check_animation_path(path: str | os.PathLike | None, flag: str = "--gif") -> None:
    """Before any sampling: the extension, matplotlib (viz extra), ffmpeg for .mp4, and a
    writable folder."""
    if path is None:
        return
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in (".gif", ".mp4"):
        raise UserError(f"{flag} {path}: must end with .gif or .mp4")
    from bodiff_jax.io.viz import ffmpeg_path, require_matplotlib

    require_matplotlib()
    if ext == ".mp4" and ffmpeg_path() is None:
        raise UserError(f"{flag} {path}: MP4 needs ffmpeg (not on PATH): install ffmpeg, or "
                        "pip install 'bodiff-jax[viz]' (imageio-ffmpeg), or write a .gif")
    check_writable(path, flag)


def _can_create_in(folder: Path) -> bool:
    """A file can be created in `folder` (tried: permissions alone miss read-only mounts)."""
    import tempfile

    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".bodiff-probe-"):
            return True
    except OSError:
        return False


def check_writable(path: str | os.PathLike | None, flag: str) -> None:
    """The file `path` can be created (its folder exists or can be made, and is writable)."""
    if path is None:
        return
    p = Path(path).expanduser()
    if p.is_dir():
        raise UserError(f"{flag} {p}: is a directory, expected a file name")
    folder = p.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise UserError(f"{flag} {p}: {folder} is not a directory")
    if not _can_create_in(folder):
        raise UserError(f"{flag} {p}: cannot create files in {folder}")
    if p.exists() and not os.access(p, os.W_OK):
        raise UserError(f"{flag} {p}: the file exists and is not writable")


def check_writable_dir(path: str | os.PathLike | None, flag: str) -> None:
    if path is None:
        return
    p = Path(path).expanduser()
    if p.exists() and not p.is_dir():
        raise UserError(f"{flag} {p}: exists and is not a directory")
    folder = p
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir() or not _can_create_in(folder):
        raise UserError(f"{flag} {p}: cannot create files in {folder}")
