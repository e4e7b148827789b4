"""Experiment configuration: frozen, keyword-only dataclasses that round-trip through JSON.

An `ExperimentConfig` names everything a training run needs (model, diffusion, data, training
hyper-parameters). `to_dict` / `from_dict` give a JSON-able form that records the model config's
type name, so a checkpoint that stores it can rebuild the model with no other file
(nanoGPT-style).

    cfg = ExperimentConfig(name="tiny", model=DiTConfig.tiny())
    assert from_dict(json.loads(json.dumps(to_dict(cfg)))) == cfg

The model config is any config type of the model table `bodiff_jax.models.MODELS` (DiTConfig,
UNetConfig, AvatarPoserConfig).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Literal

from bodiff_jax import models
from bodiff_jax.data.augment import AugmentConfig
from bodiff_jax.diffusion.schedule import DiffusionConfig

__all__ = [
    "DataConfig",
    "ExperimentConfig",
    "TrainConfig",
    "apply_overrides",
    "config_diff",
    "field_types",
    "from_dict",
    "model_config_types",
    "parse_value",
    "to_dict",
]

def model_config_types() -> dict[str, type]:
    """Type name -> class of every model config (the rows of bodiff_jax.models.MODELS)."""
    return {cls.__name__: cls for cls in models.MODELS}


@dataclasses.dataclass(frozen=True, kw_only=True)
class DataConfig:
    """Where the prepared motion data is and how it is cut into windows.

    root: a prepared directory (`bodiff prepare ... --out DIR`); None = the bundled synthetic
      set, generated and prepared on first use (cached, see bodiff_jax.data.prepare).
    window: W, frames a training window (official 41).
    augment: augmentation of the TRAINING windows (bodiff_jax.data.augment: yaw, mirror, time
      stretch, tracker noise, dropouts); the default is all off (the windows as prepared).
      Validation windows are never augmented. On the command line:
      `--data.augment.mirror-prob 0.5 --data.augment.stretch 0.8,1.25`.
    """

    root: str | None = None
    window: int = 41
    train_split: str = "train"
    val_split: str = "test"
    augment: AugmentConfig = dataclasses.field(default_factory=AugmentConfig)

    def __post_init__(self):
        if self.window < 1:
            raise ValueError(f"data.window must be >= 1, got {self.window}")
        if not isinstance(self.augment, AugmentConfig):  # a bad config is a user error
            raise ValueError(  # noqa: TRY004
                f"data.augment must be an AugmentConfig, got {self.augment!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Optimisation and bookkeeping. Defaults = the official BoDiffusion run (docs/REFERENCE.md section 8).

    batch_size is PER DEVICE (as the official "512 per GPU"); the global batch is
    batch_size * jax.device_count(), and with lr_scale_by_devices the learning rate is
    lr * jax.device_count() (the official "lr times the number of GPUs").
    ema_warmup uses decay min(ema_decay, (1 + step) / (10 + step)) so that a short run's EMA is
    not dominated by the initial weights (the official run uses a constant 0.9999).
    eval_every / ckpt_every of 0 disable them (a final checkpoint is always written).
    time_budget_s: seconds of training (with a checkpoint at the end). The clock starts when
    the data is ready and the first step has compiled and run, and stops during evaluation
    and checkpointing; after ~20 timed steps the lr schedule (warm-up shortened to at most a
    tenth, cosine decay) is laid over the steps the budget fits, capped at num_steps, which
    is otherwise the schedule's length. The run's last line warns when it ended inside the
    warm-up or after fewer than 100 steps.
    compute_dtype "bfloat16": mixed precision. The loss sees a bfloat16 copy of every weight
    matrix (ndim >= 2; biases stay float32), so the DiT blocks' GEMMs take bfloat16 operands
    with float32 accumulation; the master weights, gradients, optimizer state, LayerNorm,
    softmax, the residual stream and the loss stay float32. Fast where the CPU has
    AVX512-BF16 / AMX and on GPUs; on AVX2-only CPUs it is slower (benchmarks/README.md).
    "auto" (the CPU recipes' choice): bfloat16 for a DiT where bfloat16 GEMMs are native
    (GPUs; CPUs with the avx512_bf16 or amx_bf16 flag), float32 elsewhere and for the other
    backbones (`train.resolve_compute_dtype`; the run's first line says which).
    eval_sample_frames > 0 also samples that many frames of one validation sequence with
    `eval_sample_steps` DDIM steps and logs its MPJPE (needs bodiff_jax.inference.sequence).
    snapshot_at_s: training seconds (the clock above, also without a budget) at which the
    state is saved to `workdir/snapshots/<mark>s/` (a checkpoint that
    `checkpoint.load_inference_checkpoint` reads, with `snapshot.json`: mark, seconds, step,
    lr), never pruned; positive, increasing, each <= time_budget_s when a budget is set.
    Marks the run ends before reaching are saved with the final state (`reached: false`).
    """

    lr: float = 1e-5
    lr_scale_by_devices: bool = True
    batch_size: int = 512
    weight_decay: float = 0.0
    adam_b1: float = 0.9
    adam_b2: float = 0.999
    adam_eps: float = 1e-8
    ema_decay: float = 0.9999
    ema_warmup: bool = False
    warmup_steps: int = 0
    lr_schedule: Literal["constant", "cosine"] = "constant"
    grad_clip: float | None = None
    num_steps: int = 600_000
    log_every: int = 100
    eval_every: int = 10_000
    ckpt_every: int = 10_000
    keep_checkpoints: int = 3
    seed: int = 0
    val_batches: int = 8
    eval_sample_frames: int = 0
    eval_sample_steps: int = 10
    time_budget_s: float | None = None
    progress_bar: bool = True
    compute_dtype: Literal["float32", "bfloat16", "auto"] = "float32"
    snapshot_at_s: tuple[float, ...] = ()

    def __post_init__(self):
        positive = ("lr", "batch_size", "num_steps", "log_every", "keep_checkpoints")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"train.{name} must be > 0, got {getattr(self, name)}")
        nonneg = ("weight_decay", "warmup_steps", "eval_every", "ckpt_every", "val_batches",
                  "eval_sample_frames", "eval_sample_steps")
        for name in nonneg:
            if getattr(self, name) < 0:
                raise ValueError(f"train.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"train.ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(
                f"train.lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}")
        if self.grad_clip is not None and self.grad_clip <= 0:
            raise ValueError(f"train.grad_clip must be > 0 or None, got {self.grad_clip}")
        if self.compute_dtype not in ("float32", "bfloat16", "auto"):
            raise ValueError("train.compute_dtype must be 'float32', 'bfloat16' or 'auto', got "
                             f"{self.compute_dtype!r}")
        if self.time_budget_s is not None and self.time_budget_s <= 0:
            raise ValueError(f"train.time_budget_s must be > 0 or None, got {self.time_budget_s}")
        self._check_snapshot_marks()

    def _check_snapshot_marks(self) -> None:
        marks = self.snapshot_at_s
        if not isinstance(marks, tuple):
            raise ValueError(  # noqa: TRY004 - a bad config value is a user error
                f"train.snapshot_at_s must be a tuple of seconds, got {marks!r}")
        for i, mark in enumerate(marks):
            if isinstance(mark, bool) or not isinstance(mark, (int, float)) or not (
                    mark > 0 and mark < float("inf")):
                raise ValueError(f"train.snapshot_at_s[{i}] must be a positive number of "
                                 f"seconds, got {mark!r}")
            if i and mark <= marks[i - 1]:
                raise ValueError(f"train.snapshot_at_s must be increasing, got {marks!r} "
                                 f"({mark!r} after {marks[i - 1]!r})")
        if marks and self.time_budget_s is not None and marks[-1] > self.time_budget_s:
            raise ValueError(f"train.snapshot_at_s: mark {marks[-1]!r} s is past "
                             f"train.time_budget_s = {self.time_budget_s!r} s")


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExperimentConfig:
    """A whole run: `model` is a config of the model table (DiTConfig, UNetConfig,
    AvatarPoserConfig)."""

    name: str = "experiment"
    model: Any
    diffusion: DiffusionConfig = dataclasses.field(default_factory=DiffusionConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)

    def __post_init__(self):
        if type(self.model) not in models.MODELS:
            known = ", ".join(sorted(model_config_types()))
            raise ValueError(f"model must be a model config ({known}), got {self.model!r}")
        model_window = getattr(self.model, "window", None)
        if model_window is not None and model_window != self.data.window:
            raise ValueError(
                f"model.window ({model_window}) != data.window ({self.data.window}): "
                "set both (e.g. --model.window 81 --data.window 81)")


# ---------------------------------------------------------------------------------------------
# JSON round trip


def _plain(value):
    """Dataclass fields -> JSON-able values (tuples become lists, nested configs dicts)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _dataclass_dict(value)
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    return value


def _dataclass_dict(obj) -> dict:
    return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}


def to_dict(config: ExperimentConfig) -> dict:
    """JSON-able dict of `config`; `model["type"]` records the model config class name."""
    return {
        "name": config.name,
        "model": {"type": type(config.model).__name__, **_dataclass_dict(config.model)},
        "diffusion": {"type": type(config.diffusion).__name__,
                      **_dataclass_dict(config.diffusion)},
        "data": _dataclass_dict(config.data),
        "train": _dataclass_dict(config.train),
    }


def _tupled(value):
    if isinstance(value, list):
        return tuple(_tupled(v) for v in value)
    return value


def _build(cls: type, values: dict, where: str):
    if not isinstance(values, dict):
        raise ValueError(  # noqa: TRY004 - a bad config file is a user error: ValueError
            f"config section {where!r} must be a mapping, got {values!r}")
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(
            f"unknown config key(s) {', '.join(f'{where}.{k}' for k in unknown)} "
            f"for {cls.__name__} (known: {', '.join(sorted(names))})")
    nested = {k: tp for k, tp in field_types(cls).items()
              if isinstance(tp, type) and dataclasses.is_dataclass(tp)}  # e.g. data.augment
    values = {k: _build(nested[k], v, f"{where}.{k}") if k in nested else _tupled(v)
              for k, v in values.items()}
    try:
        return cls(**values)
    except TypeError as err:
        raise ValueError(f"config section {where!r} ({cls.__name__}): {err}") from err


def from_dict(d: dict) -> ExperimentConfig:
    """Inverse of `to_dict`; missing keys take their defaults, unknown keys raise ValueError."""
    d = dict(d)
    model = dict(d.pop("model", None) or {})
    type_name = model.pop("type", None)
    types_ = model_config_types()
    if type_name not in types_:
        raise ValueError(
            f"config model.type {type_name!r} is not a known model config "
            f"(known: {', '.join(sorted(types_))})")
    kwargs: dict[str, Any] = {"model": _build(types_[type_name], model, "model")}
    if "diffusion" in d:
        diffusion = dict(d.pop("diffusion"))
        diffusion.pop("type", None)
        kwargs["diffusion"] = _build(DiffusionConfig, diffusion, "diffusion")
    if "data" in d:
        kwargs["data"] = _build(DataConfig, d.pop("data"), "data")
    if "train" in d:
        kwargs["train"] = _build(TrainConfig, d.pop("train"), "train")
    if "name" in d:
        kwargs["name"] = d.pop("name")
    if d:
        raise ValueError(f"unknown top-level config key(s): {', '.join(sorted(d))}")
    return ExperimentConfig(**kwargs)


def config_diff(a: dict, b: dict, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """Leaves that differ between two `to_dict` outputs: [(dotted key, a value, b value)]."""
    out = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key, "<missing>"), b.get(key, "<missing>")
        name = f"{prefix}{key}"
        if isinstance(va, dict) and isinstance(vb, dict):
            out += config_diff(va, vb, name + ".")
        elif va != vb:
            out.append((name, va, vb))
    return out


# ---------------------------------------------------------------------------------------------
# Field types (used by the command line's dotted overrides)


def field_types(cls: type) -> dict[str, Any]:
    """Resolved type hints of a config dataclass's init fields."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints.get(f.name, Any) for f in dataclasses.fields(cls) if f.init}


def _is_union(tp) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType)


def parse_value(text: str, tp, where: str = "value"):
    """Parses command-line `text` as type `tp` (int, float, bool, str, Literal, Optional,
    tuple[...]); raises ValueError naming `where` when it does not fit."""
    if _is_union(tp):
        args = typing.get_args(tp)
        if type(None) in args and text.lower() in ("none", "null"):
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return parse_value(text, arg, where)
            except ValueError as err:
                errors.append(str(err))
        raise ValueError(f"{where}: cannot parse {text!r} as {tp}")
    origin = typing.get_origin(tp)
    if origin is Literal:
        choices = typing.get_args(tp)
        for choice in choices:
            if str(choice) == text:
                return choice
        raise ValueError(f"{where}: {text!r} is not one of {', '.join(map(str, choices))}")
    if origin is tuple:
        args = typing.get_args(tp)
        parts = [p for p in text.replace(" ", "").split(",") if p] if text else []
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(parse_value(p, args[0], where) for p in parts)
        if len(args) != len(parts):
            raise ValueError(f"{where}: expected {len(args)} comma-separated values, got {text!r}")
        return tuple(parse_value(p, a, where) for p, a in zip(parts, args))
    if tp is bool:
        low = text.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{where}: {text!r} is not a boolean (true/false)")
    if tp is int:
        try:
            return int(text.replace("_", ""))
        except ValueError:
            f = float(text)  # accept 1e5
            if f != int(f):
                raise ValueError(f"{where}: {text!r} is not an integer") from None
            return int(f)
    if tp is float:
        try:
            return float(text)
        except ValueError:
            raise ValueError(f"{where}: {text!r} is not a number") from None
    if tp is str or tp is Any:
        return text
    raise ValueError(f"{where}: cannot parse values of type {tp} from the command line")


def apply_overrides(config: ExperimentConfig, overrides: dict[str, Any]) -> ExperimentConfig:
    """`config` with dotted keys set ({"train.lr": 3e-5, "model.width": 64, "name": "x"}).

    All overrides are applied in one go, so coupled fields (model.window and data.window) can
    change together without tripping the consistency checks half way."""
    top: dict[str, Any] = {}
    sections: dict[str, dict[str, Any]] = {}
    nested: dict[tuple[str, str], dict[str, Any]] = {}
    names = {f.name for f in dataclasses.fields(config)}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if head not in names:
            raise ValueError(f"unknown config key {key!r} (sections: {', '.join(sorted(names))})")
        if not rest:
            top[head] = value
            continue
        section = getattr(config, head)
        inner, _, leaf = rest.partition(".")  # a nested config: data.augment.mirror_prob
        fields = {f.name for f in dataclasses.fields(section)} if dataclasses.is_dataclass(
            section) else set()
        if inner not in fields:
            raise ValueError(f"unknown config key {key!r} ({type(section).__name__} has "
                             f"{', '.join(sorted(fields))})")
        if not leaf:
            sections.setdefault(head, {})[inner] = value
            continue
        sub = getattr(section, inner)
        sub_fields = ({f.name for f in dataclasses.fields(sub)} if dataclasses.is_dataclass(sub)
                      else set())
        if leaf not in sub_fields:
            raise ValueError(
                f"unknown config key {key!r} ("
                + (f"{type(sub).__name__} has {', '.join(sorted(sub_fields))})" if sub_fields
                   else f"{head}.{inner} has no fields)"))
        nested.setdefault((head, inner), {})[leaf] = value
    for (head, inner), values in nested.items():
        base = sections.get(head, {}).get(inner, getattr(getattr(config, head), inner))
        sections.setdefault(head, {})[inner] = dataclasses.replace(base, **values)
    for head, values in sections.items():
        top[head] = dataclasses.replace(getattr(config, head), **values)
    return dataclasses.replace(config, **top)
