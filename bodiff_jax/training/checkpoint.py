"""Orbax checkpoints of a training run that survive SIGKILL at any moment.

Layout (one directory per step, written by `ocp.CheckpointManager`):

    workdir/checkpoints/<step>/
        params/     StandardSave {"params", "ema_params"}       (what inference needs)
        opt/        StandardSave {"opt_state", "step"}
        config/     JsonSave  bodiff_jax.config.to_dict(ExperimentConfig)
        data/       JsonSave  the training data iterator's state
        bodiff_manifest.json   size + sha256 of every file above (written after Orbax commits)

Crash safety: Orbax writes a step into `<step>.orbax-checkpoint-tmp-*` and renames it when
complete, so a kill during a save leaves only a tmp directory, which is reported and never
read. A finished step is checked against its manifest (a missing, truncated or altered file is
caught), then restored; a step that fails any check is reported, moved to
`workdir/checkpoints.corrupt/` (training only) and the previous step is tried. A step killed
between Orbax's commit and the manifest has no manifest: it is restored only if Orbax calls it
finalized, can read all of it, and every value is finite (parameters also below 1e20 in
magnitude); it is then reported as "verified without a manifest". A step with a file that
cannot be read now (permission denied, an I/O error) is not damaged: it raises
`CheckpointUnreadableError` (never moved, never skipped) so that a fixable problem does not turn
into a silent fallback.

Mismatches are not corruption: restoring into a model whose config or parameter shapes differ
raises `CheckpointMismatchError` naming the key and both values / shapes.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
import orbax.checkpoint as ocp
from etils import epath

from bodiff_jax import config as config_lib
from bodiff_jax.io import fileio
from bodiff_jax import models
from bodiff_jax.errors import UserError
from bodiff_jax.provenance import provenance

__all__ = [
    "CheckpointMismatchError",
    "CheckpointStore",
    "CheckpointUnreadableError",
    "CorruptCheckpointError",
    "InferenceCheckpoint",
    "Restored",
    "find_checkpoint_dir",
    "load_inference_checkpoint",
]

MANIFEST = "bodiff_manifest.json"
ITEMS = ("params", "opt", "config", "data")
TMP_MARKER = ".orbax-checkpoint-tmp"


class CheckpointMismatchError(UserError):
    """The checkpoint belongs to another model / config than the one asked for."""


class CorruptCheckpointError(UserError):
    """A checkpoint step is incomplete or damaged (never loaded)."""


class CheckpointUnreadableError(UserError):
    """A file of a checkpoint step cannot be read now (permissions, I/O): not damage."""


# parameters of a trained network never come near this; a flipped exponent bit does
_MAX_PARAM_MAGNITUDE = 1e20


class Restored(NamedTuple):
    """A restored training checkpoint: state, the data iterator's state, config, step, path."""
    state: Any  # the caller's state type (TrainState), arrays placed as the abstract state says
    data_state: dict | None  # the data iterator's state at `step`
    config: config_lib.ExperimentConfig  # the config stored in the checkpoint
    step: int
    path: Path


def _report(msg: str) -> None:
    """One "[checkpoint]" line on stderr, from process 0 only (every process of a
    multi-process run sees the same steps)."""
    if jax.process_index() != 0:
        return
    print(f"[checkpoint] {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# JSON encoding of the data iterator state (ints, floats, strings, numpy arrays, nested)


def encode_json_tree(obj):
    """A JSON-able copy of a tree of dicts / lists / NumPy arrays and scalars (arrays as
    {'__ndarray__', 'dtype', 'shape'}); decode_json_tree inverts it."""
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": obj.tolist(), "dtype": str(obj.dtype), "shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {str(k): encode_json_tree(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [encode_json_tree(v) for v in obj]
    return obj


def decode_json_tree(obj):
    """The tree encode_json_tree encoded, arrays rebuilt with their dtype and shape."""
    if isinstance(obj, dict):
        if "__ndarray__" in obj:
            return np.asarray(obj["__ndarray__"], dtype=obj["dtype"]).reshape(obj["shape"])
        return {k: decode_json_tree(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [decode_json_tree(v) for v in obj]
    return obj


# ---------------------------------------------------------------------------------------------
# Manifest: size + sha256 of every file of a committed step


def _unreadable(path: Path, err: OSError) -> CheckpointUnreadableError:
    return CheckpointUnreadableError(
        f"{path}: cannot be read ({type(err).__name__}: {err.strerror or err}); the step is "
        "left as it is: fix the file's permissions (or the disk) and run again")


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except FileNotFoundError:
        raise CorruptCheckpointError(f"{path}: file listed in the manifest is missing") from None
    except OSError as err:
        raise _unreadable(path, err) from None
    return h.hexdigest()


def _check_readable(step_dir: Path) -> None:
    """Every file of the step can be opened (raises CheckpointUnreadableError otherwise)."""
    for p in _step_files(step_dir) + [step_dir / MANIFEST]:
        if not p.exists():
            continue
        try:
            fd = os.open(p, os.O_RDONLY)
        except OSError as err:
            raise _unreadable(p, err) from None
        os.close(fd)


def _step_files(step_dir: Path) -> list[Path]:
    return sorted(p for p in step_dir.rglob("*") if p.is_file() and p.name != MANIFEST)


def write_manifest(step_dir: Path) -> None:
    """Writes step_dir's manifest: the size and SHA-256 of every file of the step."""
    files = {str(p.relative_to(step_dir)): {"size": p.stat().st_size, "sha256": _file_digest(p)}
             for p in _step_files(step_dir)}
    fileio.write_json(step_dir / MANIFEST, {"files": files})


METADATA = "bodiff_meta.json"


def write_metadata(step_dir: Path, step: int) -> None:
    """`<step>/bodiff_meta.json`: the package version, git commit (None outside a source
    checkout), step and wall time of the save (written before the manifest, which covers it)."""
    now = time.time()
    fileio.write_json(step_dir / METADATA, {
        **provenance(), "step": int(step), "saved_unix": round(now, 3),
        "saved_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(now))})


SAMPLING_STEPS = "sampling_steps.json"


def write_sampling_steps(step_dir: str | os.PathLike, record: dict) -> Path:
    """`<step>/sampling_steps.json`: a measured steps / accuracy curve and the default sampling
    steps taken from it (written after training, so outside the manifest, which it does not
    change). record: {"default_steps": int, "curve": ..., ...}."""
    if int(record.get("default_steps", 0)) < 1:
        raise ValueError(f"record needs default_steps >= 1, got {record.get('default_steps')}")
    path = Path(step_dir) / SAMPLING_STEPS
    fileio.write_json(path, record)
    return path


def read_sampling_steps(step_dir: str | os.PathLike) -> dict | None:
    """The record of `write_sampling_steps` for a step folder, or None (none measured, or
    unreadable: then the caller's default applies)."""
    path = Path(step_dir) / SAMPLING_STEPS
    try:
        record = json.loads(path.read_text())
        return record if int(record["default_steps"]) >= 1 else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


def verify_step_dir(step_dir: Path) -> bool:
    """Raises CorruptCheckpointError if `step_dir` is incomplete or differs from its manifest.
    Returns True when a manifest vouched for every file, False when there is none."""
    for item in ITEMS:
        if not (step_dir / item).is_dir():
            raise CorruptCheckpointError(f"{step_dir}: item directory {item!r} is missing")
    _check_readable(step_dir)
    manifest = step_dir / MANIFEST
    if not manifest.exists():
        if not ocp.path.step.is_path_finalized(epath.Path(step_dir)):
            raise CorruptCheckpointError(f"{step_dir}: no manifest and Orbax does not call "
                                         "the step finalized")
        return False
    try:
        files = json.loads(manifest.read_text())["files"]
    except (ValueError, KeyError, TypeError) as err:
        raise CorruptCheckpointError(f"{manifest}: unreadable manifest ({err})") from err
    for rel, want in files.items():
        path = step_dir / rel
        if not path.is_file():
            raise CorruptCheckpointError(f"{path}: file listed in the manifest is missing")
        size = path.stat().st_size
        if size != want["size"]:
            raise CorruptCheckpointError(
                f"{path}: {size} bytes, the manifest says {want['size']} (truncated?)")
        if _file_digest(path) != want["sha256"]:
            raise CorruptCheckpointError(f"{path}: contents differ from the manifest (sha256)")
    return True


# ---------------------------------------------------------------------------------------------
# Reading one step directory


def _read_json(step_dir: Path, item: str):
    try:
        return ocp.JsonCheckpointHandler().restore(
            epath.Path(step_dir / item), args=ocp.args.JsonRestore())
    except Exception as err:  # any failure to read means a damaged step
        raise CorruptCheckpointError(f"{step_dir / item}: cannot be read ({err})") from err


def read_config(step_dir: Path) -> config_lib.ExperimentConfig:
    """The ExperimentConfig stored in a step directory (CorruptCheckpointError if unreadable)."""
    d = _read_json(step_dir, "config")
    try:
        return config_lib.from_dict(d)
    except ValueError as err:
        raise CheckpointMismatchError(f"{step_dir / 'config'}: {err}") from err


def _key_name(entry) -> str:
    for attr in ("key", "idx", "name"):  # DictKey, SequenceKey, GetAttrKey
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def _shape_table(tree) -> dict[str, tuple[tuple, str]]:
    """'/'-joined key path -> (shape, dtype); NamedTuples and the dicts/lists Orbax stores them
    as give the same paths (field names vs dict keys)."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {"/".join(_key_name(k) for k in path): (tuple(leaf.shape), str(np.dtype(leaf.dtype)))
            for path, leaf in leaves}


def check_shapes(step_dir: Path, item: str, abstract) -> None:
    """Raises CheckpointMismatchError naming the first keys whose shapes/dtypes differ."""
    try:
        meta = ocp.StandardCheckpointHandler().metadata(epath.Path(step_dir / item)).tree
    except Exception as err:
        raise CorruptCheckpointError(f"{step_dir / item}: metadata unreadable ({err})") from err
    saved, wanted = _shape_table(meta), _shape_table(abstract)
    problems = []
    for key in sorted(set(saved) | set(wanted)):
        if key not in saved:
            problems.append(f"{item}/{key}: missing in the checkpoint, model wants "
                            f"{wanted[key][0]} {wanted[key][1]}")
        elif key not in wanted:
            problems.append(f"{item}/{key}: in the checkpoint {saved[key][0]} {saved[key][1]}, "
                            "not in the model")
        elif saved[key] != wanted[key]:
            problems.append(f"{item}/{key}: checkpoint shape {saved[key][0]} {saved[key][1]}, "
                            f"model shape {wanted[key][0]} {wanted[key][1]}")
    if problems:
        more = f" (and {len(problems) - 5} more)" if len(problems) > 5 else ""
        raise CheckpointMismatchError(
            f"checkpoint {step_dir} does not fit the model: " + "; ".join(problems[:5]) + more)


def _restore_item(step_dir: Path, item: str, abstract):
    try:
        return ocp.StandardCheckpointHandler().restore(
            epath.Path(step_dir / item), args=ocp.args.StandardRestore(abstract))
    except Exception as err:
        raise CorruptCheckpointError(f"{step_dir / item}: restore failed ({err})") from err


def check_values(step_dir: Path, trees: dict[str, Any]) -> None:
    """Raises CorruptCheckpointError when a restored value is NaN / inf, or a parameter's
    magnitude is implausible (above 1e20: a flipped exponent bit). trees: name -> pytree."""
    for name, tree in trees.items():
        leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
        for path, leaf in leaves:
            arr = np.asarray(jax.device_get(leaf))
            if not np.issubdtype(arr.dtype, np.inexact):
                continue
            key = name + "/" + "/".join(_key_name(k) for k in path)
            if not np.all(np.isfinite(arr)):
                raise CorruptCheckpointError(
                    f"{step_dir}: {key} holds {int(np.sum(~np.isfinite(arr)))} non-finite "
                    "values")
            if name in ("params", "ema_params") and arr.size and \
                    float(np.max(np.abs(arr))) > _MAX_PARAM_MAGNITUDE:
                raise CorruptCheckpointError(
                    f"{step_dir}: {key} holds a value of magnitude "
                    f"{float(np.max(np.abs(arr))):.3g} (implausible for a parameter)")


def check_config(saved: config_lib.ExperimentConfig, current: config_lib.ExperimentConfig,
                 where: Path) -> list[tuple[str, Any, Any]]:
    """Raises CheckpointMismatchError if model / diffusion / data differ; returns the other
    differences (allowed on resume: train.*, e.g. a longer num_steps; name; data.root, e.g. a
    moved dataset)."""
    diffs = config_lib.config_diff(config_lib.to_dict(saved), config_lib.to_dict(current))
    fatal = [d for d in diffs if d[0].split(".")[0] in ("model", "diffusion", "data")
             and d[0] != "data.root"]
    if fatal:
        lines = "; ".join(f"{k}: checkpoint {a!r}, config {b!r}" for k, a, b in fatal)
        raise CheckpointMismatchError(
            f"checkpoint {where} was written for another experiment: {lines}. "
            "Use a new --workdir, or the checkpoint's config.")
    return [d for d in diffs if d not in fatal]


# ---------------------------------------------------------------------------------------------


def _is_step_name(name: str) -> bool:
    return name.isdigit()


class CheckpointStore:
    """Saves and restores training state under `directory` (= workdir/checkpoints).

    Saves are synchronous (a step is complete on disk when `save` returns), keep the newest
    `keep` steps, and are done by every process (Orbax coordinates); the manifest and the
    quarantine of damaged steps are done by process 0.
    """

    def __init__(self, directory: str | os.PathLike, *, keep: int = 3):
        self.directory = Path(directory).absolute()
        self.directory.mkdir(parents=True, exist_ok=True)
        self.reports: list[str] = []
        for tmp in sorted(p for p in self.directory.iterdir() if TMP_MARKER in p.name):
            self._note(f"incomplete checkpoint {tmp.name} (interrupted save): ignored, removed")
        options = ocp.CheckpointManagerOptions(
            preservation_policy=ocp.checkpoint_managers.LatestN(keep),
            enable_async_checkpointing=False,
            cleanup_tmp_directories=True,
            create=True,
        )
        self._manager = ocp.CheckpointManager(epath.Path(self.directory), options=options)

    def _note(self, msg: str) -> None:
        self.reports.append(msg)
        _report(msg)

    def steps(self) -> list[int]:
        """Committed steps, oldest first."""
        return sorted(int(p.name) for p in self.directory.iterdir()
                      if p.is_dir() and _is_step_name(p.name))

    def save(self, step: int, state, config: config_lib.ExperimentConfig,
             data_state: dict | None = None) -> Path:
        """Writes `state` (a TrainState-like NamedTuple) at `step`; returns the step dir."""
        self._manager.reload()  # see steps moved to quarantine by restore
        args = ocp.args.Composite(
            params=ocp.args.StandardSave({"params": state.params,
                                          "ema_params": state.ema_params}),
            opt=ocp.args.StandardSave({"opt_state": state.opt_state, "step": state.step}),
            config=ocp.args.JsonSave(config_lib.to_dict(config)),
            data=ocp.args.JsonSave(encode_json_tree(data_state or {})),
        )
        self._manager.save(int(step), args=args, force=True)
        self._manager.wait_until_finished()
        step_dir = self.directory / str(int(step))
        if jax.process_index() == 0:
            write_metadata(step_dir, int(step))
            write_manifest(step_dir)
        return step_dir

    def _quarantine(self, step_dir: Path) -> None:
        if jax.process_index() != 0:
            return
        dest_root = self.directory.parent / (self.directory.name + ".corrupt")
        dest_root.mkdir(exist_ok=True)
        dest = dest_root / f"{step_dir.name}-{int(time.time() * 1000)}"
        shutil.move(str(step_dir), str(dest))
        self._note(f"moved the damaged step to {dest}")

    def restore_latest(self, abstract_state, config: config_lib.ExperimentConfig | None = None,
                       *, quarantine: bool = True) -> Restored | None:
        """Newest restorable step into `abstract_state`'s structure / shapes / shardings, or None
        if there is none. Damaged steps are reported (and quarantined), mismatches raise."""
        for step in reversed(self.steps()):
            step_dir = self.directory / str(step)
            try:
                restored = restore_step_dir(step_dir, abstract_state, config)
            except CorruptCheckpointError as err:
                self._note(f"step {step} is damaged, skipped: {err}")
                if quarantine:
                    self._quarantine(step_dir)
                continue
            return restored
        return None

    def close(self) -> None:
        """Waits for pending saves and releases the Orbax manager."""
        self._manager.close()


def restore_step_dir(step_dir: Path, abstract_state,
                     config: config_lib.ExperimentConfig | None = None) -> Restored:
    """Verifies and restores one step directory (see the module docstring for the checks)."""
    step_dir = Path(step_dir).absolute()  # Orbax refuses relative paths
    manifested = verify_step_dir(step_dir)
    saved_config = read_config(step_dir)
    if config is not None:
        for key, old, new in check_config(saved_config, config, step_dir):
            _report(f"resuming with {key} = {new!r} (checkpoint had {old!r})")
    params_abs = {"params": abstract_state.params, "ema_params": abstract_state.ema_params}
    opt_abs = {"opt_state": abstract_state.opt_state, "step": abstract_state.step}
    check_shapes(step_dir, "params", params_abs)
    check_shapes(step_dir, "opt", opt_abs)
    params = _restore_item(step_dir, "params", params_abs)
    opt = _restore_item(step_dir, "opt", opt_abs)
    data_state = decode_json_tree(_read_json(step_dir, "data")) or None
    if not manifested:  # no sha256 to vouch for the values: they must at least be plausible
        check_values(step_dir, {"params": params["params"], "ema_params": params["ema_params"],
                                "opt_state": opt["opt_state"]})
        _report(f"{step_dir}: no manifest (killed before it was written); verified by Orbax's "
                "own check and finite values")
    state = type(abstract_state)(params=params["params"], opt_state=opt["opt_state"],
                                 ema_params=params["ema_params"], step=opt["step"])
    return Restored(state=state, data_state=data_state, config=saved_config,
                    step=int(np.asarray(opt["step"])), path=step_dir)


def _candidate_step_dirs(path: Path) -> list[Path]:
    if (path / "params").is_dir() and (path / "config").is_dir():
        return [path]
    for root in (path / "checkpoints", path):
        if root.is_dir():
            steps = sorted((int(p.name) for p in root.iterdir()
                            if p.is_dir() and _is_step_name(p.name)), reverse=True)
            if steps:
                return [root / str(s) for s in steps]
    return []


def find_checkpoint_dir(path: str | os.PathLike) -> Path:
    """The newest committed step dir under a workdir, a checkpoints dir, or a step dir itself."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such checkpoint or workdir")
    candidates = _candidate_step_dirs(path)
    if not candidates:
        raise FileNotFoundError(f"{path}: no committed checkpoint step found")
    return candidates[0]


class InferenceCheckpoint(NamedTuple):
    """What inference needs of a checkpoint: ema_params, params, config, the step_dir
    actually loaded (after any fallback past damaged steps) and its step (-1 if unnamed)."""
    ema_params: Any
    params: Any
    config: config_lib.ExperimentConfig
    step_dir: Path  # the step actually loaded (after any fallback)
    step: int


def load_inference_checkpoint(path: str | os.PathLike) -> InferenceCheckpoint:
    """The newest verified step of a workdir, its checkpoints/ dir, or one step dir, for
    inference: nothing but the checkpoint is read (the model is rebuilt from the stored config).
    Damaged steps are reported and skipped (not moved); arrays land on the default device.
    `step_dir` / `step` name the step actually loaded."""
    path = Path(path).absolute()  # Orbax refuses relative paths
    find_checkpoint_dir(path)  # clear errors for a wrong path
    candidates = _candidate_step_dirs(path)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    for step_dir in candidates:
        try:
            manifested = verify_step_dir(step_dir)
            cfg = read_config(step_dir)
            init = functools.partial(models.init_params, config=cfg.model)
            shapes = jax.eval_shape(init, jax.random.key(0))
            shapes = jax.tree.map(
                lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=device), shapes)
            abstract = {"params": shapes, "ema_params": shapes}
            check_shapes(step_dir, "params", abstract)
            restored = _restore_item(step_dir, "params", abstract)
            if not manifested:
                check_values(step_dir, restored)
        except CorruptCheckpointError as err:
            _report(f"{step_dir} is damaged, skipped: {err}")
            continue
        if step_dir != candidates[0]:
            _report(f"loaded step {step_dir.name} ({step_dir}): the newer steps are damaged")
        step = int(step_dir.name) if step_dir.name.isdigit() else -1
        return InferenceCheckpoint(restored["ema_params"], restored["params"], cfg, step_dir,
                                   step)
    raise CorruptCheckpointError(f"{path}: every checkpoint step is damaged (see the reports)")
