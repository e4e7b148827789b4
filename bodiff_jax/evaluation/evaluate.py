"""The evaluation pipeline: sparse tracking -> predicted body -> metrics, per sequence and overall.

    sparse (T, 54) --predict_sequence--> local 6D (T, 22, 6)
        --FK (body model rest offsets)--> positions (T, 22, 3)
        --head alignment (docs/REFERENCE.md section 9)--> the head joint on the tracked head, every frame
        --motion_metrics vs ground truth--> per-sequence dict --aggregate_metrics--> overall
    (+ optional FID with a project-trained extractor, "FID (bodiff extractor)")

`inference.predict_sequence` dispatches on the model table's kind: BoDiffusion (DiT / UNet
denoisers) samples with `inference.sample_sequence`; AvatarPoser (a regressor) runs
`inference.regress_sequence`.

    result = evaluate_checkpoint("runs/tiny", data_dir=None, split="test")  # synthetic set
    print(result.overall["mpjpe_cm"])

`evaluate_checkpoint` writes `metrics.json` (options, overall, per sequence) and `metrics.md`
(the Table-1 columns, all metrics, per-sequence rows) atomically into its output directory.

Root placement: the network predicts local rotations only (the root's is its global
orientation). FK places the pelvis at the body model's rest pelvis; every frame is then
translated so that its head joint sits exactly on the tracked head position (sparse columns
36:39), which is the evaluation protocol of the paper. The root translation reported by
`place_prediction` is the one that puts the FK body there.

FID: an autoencoder over 41-frame windows of joint positions (bodiff_jax.evaluation.fid), trained once on
the training split's windows and cached in `<cache>/fid/` under a digest of the data and the
extractor settings (the cache is $BODIFF_CACHE or ~/.cache/bodiff_jax). FID compares windows of
the ground-truth test positions with windows of the predicted, head-aligned ones; numbers are
comparable between methods measured with the same extractor, never with the paper's.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from bodiff_jax.training import checkpoint as ckpt_lib
from bodiff_jax import config as config_lib
from bodiff_jax.io import convert
from bodiff_jax.evaluation import fid
from bodiff_jax import models
from bodiff_jax.geometry import skeleton
from bodiff_jax.evaluation import metrics as metrics_lib
from bodiff_jax.geometry.body_model import load_body_model
from bodiff_jax.inference.batch import predict_sequences
from bodiff_jax.data.bandai import prepare_real_default
from bodiff_jax.data.prepare import prepare_synthetic_default
from bodiff_jax.data.prepare_store import body_model_fingerprint
from bodiff_jax.data.splits import open_split
from bodiff_jax.evaluation.eval_report import EvalResult, write_results
from bodiff_jax.inference.sequence import predict_sequence
from bodiff_jax.evaluation.metrics import METRIC_KEYS
from bodiff_jax.inference.placement import place_prediction

__all__ = [
    "EvalOptions",
    "ModelPredictor",
    "cache_dir",
    "check_body_model",
    "evaluate_checkpoint",
    "evaluate_split",
    "fid_extractor_for",
    "load_model",
    "make_predictor",
    "resolve_data_dir",
]

# ---------------------------------------------------------------------------------------------
# Options and results


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvalOptions:
    """How to evaluate.

    steps / stride / sampler: BoDiffusion sampling (`inference.sample_sequence`); stride None =
      20 at W = 41 (the paper), else max(1, W // 2).
    ik_steps: AvatarPoser's optional hand IK refinement steps (0 = off, the paper's table).
    fit_trackers: after prediction, wrists onto the tracked controllers and head / wrists at the
      tracked orientations (`tracker_fit`); off = the raw model output (the paper's protocol).
    smooth_sigma: before the fit, a Gaussian filter over frames of this width (frames; 0 = off,
      the paper's protocol; `smoothing`).
    max_sequences: evaluate the first N sequences of the split (None: all).
    max_frames: crop each sequence to its first N frames (None: whole sequences).
    fid: also compute the FID; fid_steps: extractor training steps (cached);
      fid_window / fid_stride: the windows compared; fid_max_train_windows: subsample of the
      training split the extractor sees.
    seed: sampling key (sequence i uses fold_in(key(seed), i)).
    batched: predict `batch_sequences` sequences at a time through a predictor's
      `predict_many` (make_predictor's has one; the same metrics up to float32 rounding);
      False: one `predict` call a sequence.
    """

    steps: int = 50
    stride: int | None = None
    sampler: str = "official"
    ik_steps: int = 0
    fit_trackers: bool = False
    smooth_sigma: float = 0.0
    max_sequences: int | None = None
    max_frames: int | None = None
    fid: bool = True
    fid_steps: int = 300
    fid_window: int = 41
    fid_stride: int = 10
    fid_max_train_windows: int = 4000
    seed: int = 0
    batched: bool = True
    batch_sequences: int = 64

    def __post_init__(self):
        if self.batch_sequences < 1:
            raise ValueError(f"EvalOptions.batch_sequences must be >= 1, got "
                             f"{self.batch_sequences}")
        if self.steps < 1:
            raise ValueError(f"EvalOptions.steps must be >= 1, got {self.steps}")
        if self.stride is not None and self.stride < 1:
            raise ValueError(f"EvalOptions.stride must be >= 1 or None, got {self.stride}")
        if self.sampler not in ("official", "ddim", "ddpm", "dpmpp2m"):
            raise ValueError(f"EvalOptions.sampler must be official|ddim|ddpm|dpmpp2m, got "
                             f"{self.sampler!r}")
        for name in ("max_sequences", "max_frames"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"EvalOptions.{name} must be >= 1 or None, got {value}")
        if self.max_frames is not None and self.max_frames < metrics_lib.MIN_FRAMES:
            raise ValueError(f"EvalOptions.max_frames must be >= {metrics_lib.MIN_FRAMES} "
                             f"(the jitter needs them), got {self.max_frames}")
        for name in ("ik_steps", "fid_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"EvalOptions.{name} must be >= 0, got {getattr(self, name)}")
        if self.fid_window < 2 or self.fid_stride < 1 or self.fid_max_train_windows < 2:
            raise ValueError("EvalOptions: fid_window >= 2, fid_stride >= 1 and "
                             "fid_max_train_windows >= 2 are needed")


# ---------------------------------------------------------------------------------------------
# Models


Predictor = Callable[[Mapping[str, Any], jax.Array], Any]  # (sequence dict, key) -> (T, 22, 6)


@dataclasses.dataclass(frozen=True)
class ModelPredictor:
    """`make_predictor`'s predictor: called with (sequence dict, key) it predicts one sequence
    (`inference.predict_sequence`); `predict_many(seqs, keys)` predicts several at once
    (`batch_inference.predict_sequences`: few compiled programs, windows of several sequences
    in one network call, spread over `devices`, default jax.local_devices()). Both read only
    the sequences' "sparse" field and give the same result up to float32 rounding."""

    params: Any
    config: Any
    options: EvalOptions
    rest_offsets: Any = None
    devices: Any = None

    def _kwargs(self) -> dict[str, Any]:
        o = self.options
        return {"steps": o.steps, "stride": o.stride, "sampler": o.sampler,
                "ik_steps": o.ik_steps, "rest_offsets": self.rest_offsets,
                "fit_trackers": o.fit_trackers, "smooth_sigma": o.smooth_sigma}

    def __call__(self, seq, key):
        return predict_sequence(self.params, self.config, seq["sparse"], key, **self._kwargs())

    def predict_many(self, seqs: Sequence[Mapping[str, Any]], keys: Sequence[jax.Array]):
        return predict_sequences(self.params, self.config, [s["sparse"] for s in seqs], keys,
                                 devices=self.devices, **self._kwargs())


def make_predictor(params, config, options: EvalOptions = EvalOptions(), *,
                   rest_offsets=None, devices=None) -> Predictor:
    """A predictor for `evaluate_split`: (sequence dict, key) -> (T, 22, 6), with a batched
    `predict_many` (ModelPredictor); it reads only the sequence's "sparse" field."""
    return ModelPredictor(params, config, options, rest_offsets, devices)


def load_model(checkpoint: str | os.PathLike, *, use_ema: bool = True):
    """(params, ExperimentConfig, step dir) of a training workdir / checkpoints dir / step dir
    (the step actually loaded), or (params, official ExperimentConfig, the file) of official
    weights (.pt / .npz)."""
    if Path(checkpoint).is_file():  # official weights: one set of parameters (use_ema moot)
        params, cfg = convert.load_official_experiment(checkpoint)
        return params, cfg, Path(checkpoint)
    ck = ckpt_lib.load_inference_checkpoint(checkpoint)  # step_dir: the step loaded
    return (ck.ema_params if use_ema else ck.params), ck.config, ck.step_dir


# ---------------------------------------------------------------------------------------------
# Data and the FID extractor


def resolve_data_dir(data_dir: str | os.PathLike | None, *, progress: bool = True) -> Path:
    """A prepared data directory; None or "synthetic" = the bundled synthetic set, "real" =
    the bundled real-motion set (each prepared on first use)."""
    if data_dir is None or str(data_dir) == "synthetic":
        return Path(prepare_synthetic_default(progress=progress))
    if str(data_dir) == "real":
        return Path(prepare_real_default(progress=progress))
    path = Path(data_dir).expanduser()
    if not path.is_dir():
        raise ValueError(f"{path}: no such data directory (expected the --out of `bodiff "
                         "prepare`)")
    return path


def cache_dir() -> Path:
    """The project cache: $BODIFF_CACHE, else ~/.cache/bodiff_jax."""
    cache = os.environ.get("BODIFF_CACHE")
    return Path(cache).expanduser() if cache else Path.home() / ".cache" / "bodiff_jax"


def _split_digest(split) -> str:
    meta = getattr(split, "meta", {}) or {}
    ident = {k: meta.get(k) for k in ("fingerprint", "listed_digest", "content_digest",
                                      "num_frames", "num_sequences", "version")}
    ident["folder"] = str(Path(split.folder).resolve()) if hasattr(split, "folder") else None
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]


def fid_extractor_for(
    train_split,
    *,
    steps: int = 300,
    window: int = 41,
    stride: int = 10,
    max_windows: int = 4000,
    seed: int = 0,
    cache: str | os.PathLike | None = None,
    progress: bool = True,
):
    """(extractor params, path) trained on the training split's position windows, cached.

    train_split: a PreparedSplit (or a data dir, then its "train" split). The extractor is
    stored at `<cache>/fid/extractor_<digest>.npz` (+ .json), the digest covering the split's
    identity and these settings; a later call with the same inputs loads it.
    """
    if isinstance(train_split, (str, os.PathLike)):
        train_split = open_split(train_split, "train")
    settings = {"steps": steps, "window": window, "stride": stride, "max_windows": max_windows,
                "seed": seed, "split": _split_digest(train_split), "kind": "positions"}
    digest = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]
    folder = Path(cache) if cache is not None else cache_dir() / "fid"
    path = folder / f"extractor_{digest}.npz"
    if path.is_file():
        try:
            params, _ = fid.load_extractor(path)
            return params, path
        except (ValueError, OSError) as err:
            _say(f"[fid] cached extractor {path} unreadable ({err}); training a new one",
                 progress)
    seqs = [np.asarray(train_split.sequence(i)["positions"]) for i in range(len(train_split))]
    windows = fid.windows_from_sequences(seqs, window, stride)  # (N, W, 22, 3)
    if windows.shape[0] > max_windows:  # an even subsample, deterministic
        pick = np.linspace(0, windows.shape[0] - 1, max_windows).round().astype(int)
        windows = windows[pick]
    t0 = time.monotonic()
    _say(f"[fid] training the FID feature extractor on {windows.shape[0]} training windows "
         f"({steps} steps; cached afterwards in {folder})", progress)

    def report(step, loss):
        _say(f"[fid]   step {step}/{steps}  loss {loss:.4f}  ({time.monotonic() - t0:.0f} s)",
             progress)

    params, losses = fid.train_extractor(jax.random.key(seed), windows, steps,
                                         progress=report if progress else None)
    fid.cache_extractor(path, params, metadata={**settings, "final_loss": float(losses[-1]),
                                                "train_windows": int(windows.shape[0])},
                        say=lambda m: _say(m, True))
    return params, path


# ---------------------------------------------------------------------------------------------
# The pipeline


def _say(msg: str, enabled: bool = True) -> None:
    if enabled:
        print(msg, file=sys.stderr, flush=True)


def _rest_offsets(body_model) -> np.ndarray:
    if body_model is None:
        return np.asarray(skeleton.default_rest_offsets(), np.float32)
    if isinstance(body_model, (str, os.PathLike)):
        body_model = load_body_model(body_model)
    return np.asarray(body_model.rest_offsets(None), np.float32)


def check_body_model(split, body_model) -> str | None:
    """A warning when `body_model` is not the one the split was prepared with, else None."""
    meta = getattr(split, "meta", None) or {}
    stored = meta.get("fingerprint")
    if stored is None:
        return None
    model = load_body_model(body_model) if isinstance(body_model, (str, os.PathLike)) or \
        body_model is None else body_model
    if body_model_fingerprint(model) != stored:
        return (f"the body model used for FK differs from the one {split.folder} was prepared "
                "with: predicted and ground-truth skeletons differ (pass the same --body-model)")
    return None


def _cropped(raw: Mapping[str, Any], max_frames: int | None) -> dict[str, Any]:
    stop = len(raw["sparse"]) if max_frames is None else max_frames
    return {k: (np.asarray(v[:stop]) if hasattr(v, "shape") else v) for k, v in raw.items()}


def evaluate_split(
    predict: Predictor,
    split,
    *,
    method: str = "model",
    options: EvalOptions = EvalOptions(),
    body_model=None,
    fid_extractor=None,
    keep_predictions: bool | Sequence[str] = False,
    progress: bool = True,
    fps: float = 60.0,
) -> EvalResult:
    """Runs `predict` on every sequence of `split` and measures it.

    predict: (sequence dict, key) -> (T, 22, 6) local 6D; sequence dicts are those of
      `PreparedSplit.sequence(i)` (cropped to options.max_frames); a model predictor reads
      only "sparse" (see make_predictor); an oracle may return seq["x0"].
    split: a PreparedSplit (or anything with __len__ and .sequence(i)).
    body_model: None (default skeleton), a path, or a BodyModel: its rest offsets drive FK.
    fid_extractor: extractor params (fid_extractor_for) to add "fid" to overall; None skips.
    keep_predictions: True keeps every sequence's placed prediction, or a list of names.
    Returns: EvalResult (sequence metrics are means over frames; overall is the mean over
      sequences, the papers' protocol).
    """
    from tqdm.auto import tqdm

    offsets = _rest_offsets(body_model)
    count = len(split) if options.max_sequences is None else min(len(split),
                                                                 options.max_sequences)
    if count == 0:
        raise ValueError(f"{getattr(split, 'folder', split)}: no sequences to evaluate")
    key = jax.random.key(options.seed)
    per_seq: list[dict[str, Any]] = []
    kept: dict[str, dict[str, np.ndarray]] = {}
    fid_real, fid_fake = [], []
    t0 = time.monotonic()
    bar = tqdm(range(count), desc=f"evaluate {method}", disable=not progress,
               file=sys.stderr, dynamic_ncols=True, mininterval=1.0, unit="seq")
    many = getattr(predict, "predict_many", None) if options.batched else None
    block = options.batch_sequences if many is not None else 1
    ready: list[tuple[int, dict[str, Any], np.ndarray]] = []

    def predicted(i):  # (i, seq, pred6d) of the next sequences, `block` predicted at a time
        seq = _cropped(split.sequence(i), options.max_frames)
        name = str(seq.get("name", f"seq_{i:04d}"))
        frames = int(seq["sparse"].shape[0])
        if frames < metrics_lib.MIN_FRAMES:
            _say(f"[eval] {name}: {frames} frames, skipped (the jitter needs "
                 f"{metrics_lib.MIN_FRAMES})", progress)
            return None
        if many is None:
            return seq, predict(seq, jax.random.fold_in(key, i))
        if not ready:  # predict this sequence and the next block - 1 together
            todo = []
            for j in range(i, min(count, i + block)):
                sj = seq if j == i else _cropped(split.sequence(j), options.max_frames)
                if int(sj["sparse"].shape[0]) >= metrics_lib.MIN_FRAMES:
                    todo.append((j, sj))
            outs = many([s for _, s in todo], [jax.random.fold_in(key, j) for j, _ in todo])
            ready.extend((j, s, o) for (j, s), o in zip(todo, outs))
        j, s, out = ready.pop(0)
        assert j == i, (j, i)
        return s, out

    for i in bar:
        got = predicted(i)
        if got is None:
            continue
        seq, pred = got
        name = str(seq.get("name", f"seq_{i:04d}"))
        frames = int(seq["sparse"].shape[0])
        pred6d = np.asarray(pred, np.float32)
        if pred6d.shape != (frames, 22, 6):
            raise ValueError(f"{method}: prediction for {name} has shape {pred6d.shape}, "
                             f"expected ({frames}, 22, 6)")
        if not np.all(np.isfinite(pred6d)):
            raise ValueError(f"{method}: prediction for {name} contains NaN/inf (diverged "
                             "model or bad input)")
        placed = place_prediction(pred6d, seq["sparse"], offsets)
        row = metrics_lib.motion_metrics(placed["positions"], placed["pose_aa"],
                                         seq["positions"], seq["pose_aa"], fps=fps)
        per_seq.append({"name": name, "frames": frames, **row})
        if keep_predictions is True or (keep_predictions and name in keep_predictions):
            kept[name] = {"positions": placed["positions"], "pose_aa": placed["pose_aa"],
                          "rot6d": pred6d, "trans": placed["trans"]}
        if fid_extractor is not None and frames >= options.fid_window:
            fid_real.append(np.asarray(seq["positions"], np.float32))
            fid_fake.append(placed["positions"])
        bar.set_postfix(mpjpe=f"{row['mpjpe_cm']:.2f}cm")
    bar.close()
    if not per_seq:
        raise ValueError(f"{method}: no sequence long enough to evaluate")
    overall = metrics_lib.aggregate_metrics(
        [{k: r[k] for k in METRIC_KEYS} for r in per_seq])
    info: dict[str, Any] = {"seconds": round(time.monotonic() - t0, 2),
                            "frames": int(sum(r["frames"] for r in per_seq))}
    if fid_extractor is not None:
        if fid_real:
            real = fid.windows_from_sequences(fid_real, options.fid_window, options.fid_stride)
            fake = fid.windows_from_sequences(fid_fake, options.fid_window, options.fid_stride)
            overall["fid"] = float(fid.compute_fid(fid_extractor, real, fake))
            info["fid_windows"] = int(real.shape[0])
        else:
            _say(f"[eval] no sequence has {options.fid_window} frames: FID skipped", progress)
    return EvalResult(method=method, per_sequence=per_seq, overall=overall,
                      predictions=kept, info=info)


# ---------------------------------------------------------------------------------------------
# One checkpoint


def _workdir_of(step_dir: Path) -> Path:
    return step_dir.parent.parent if step_dir.parent.name == "checkpoints" else step_dir.parent


def evaluate_checkpoint(
    checkpoint: str | os.PathLike,
    data_dir: str | os.PathLike | None = None,
    split: str = "test",
    *,
    out_dir: str | os.PathLike | None = None,
    options: EvalOptions = EvalOptions(),
    body_model: str | os.PathLike | None = "default",
    use_ema: bool = True,
    fid_extractor_path: str | os.PathLike | None = None,
    progress: bool = True,
) -> EvalResult:
    """Evaluates a trained model on a prepared split and writes metrics.json / metrics.md.

    checkpoint: a training workdir, its checkpoints/ dir or one step dir.
    data_dir: a prepared directory (`bodiff prepare --out`); None = the bundled synthetic set.
    out_dir: where to write (default: <workdir>/eval_<split>).
    body_model: "default" (the default skeleton) or a body model .npz/.pkl, for FK of the
      prediction (use the one the data was prepared with).
    fid_extractor_path: a saved extractor to use instead of the cached/trained one.
    """
    t0 = time.monotonic()
    params, cfg, step_dir = load_model(checkpoint, use_ema=use_ema)
    data = resolve_data_dir(data_dir, progress=progress)
    test = open_split(data, split)
    warning = check_body_model(test, body_model)
    if warning:
        _say(f"[eval] warning: {warning}", progress)
    model = load_body_model(body_model)
    offsets = _rest_offsets(model)
    extractor, extractor_path = None, None
    if options.fid:
        if fid_extractor_path is not None:
            extractor, _ = fid.load_extractor(fid_extractor_path)
            extractor_path = Path(fid_extractor_path)
        else:
            try:
                extractor, extractor_path = fid_extractor_for(
                    open_split(data, "train"), steps=options.fid_steps,
                    window=options.fid_window, stride=options.fid_stride,
                    max_windows=options.fid_max_train_windows, seed=options.seed,
                    progress=progress)
            except ValueError as err:  # no training split / no sequence as long as a window
                _say(f"[eval] cannot train the FID extractor ({err}); FID skipped", progress)
    method = models.display_name(cfg.model)
    _say(f"[eval] {method} ({cfg.name}) from {step_dir} on {data}/{split}: "
         f"{len(test)} sequences", progress)
    result = evaluate_split(make_predictor(params, cfg, options, rest_offsets=offsets), test,
                            method=method, options=options, body_model=model,
                            fid_extractor=extractor, progress=progress)
    out = Path(out_dir) if out_dir is not None else _workdir_of(step_dir) / f"eval_{split}"
    result.info.update({"checkpoint": str(step_dir), "data": str(data), "split": split,
                        "fid_extractor": str(extractor_path) if extractor_path else None,
                        "params": "ema" if use_ema else "raw",
                        "total_seconds": round(time.monotonic() - t0, 2)})
    meta = {"checkpoint": str(step_dir), "data": str(data), "split": split,
            "options": dataclasses.asdict(options), "body_model": str(body_model),
            "config": config_lib.to_dict(cfg), "params": "ema" if use_ema else "raw",
            "fid_extractor": str(extractor_path) if extractor_path else None}
    json_path, md_path = write_results(
        out, [result], meta=meta, title=f"{method} on {split}",
        notes=[f"checkpoint `{step_dir}`, data `{data}`, split `{split}`, "
               f"{result.overall['num_sequences']} sequences, sampler {options.sampler} "
               f"{options.steps} steps" if models.is_denoiser(cfg.model) else
               f"checkpoint `{step_dir}`, data `{data}`, split `{split}`, "
               f"{result.overall['num_sequences']} sequences"])
    result.info.update({"metrics_json": str(json_path), "metrics_md": str(md_path)})
    return result
