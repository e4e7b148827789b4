"""The CPU-sized recipe of the experiment scripts and `bodiff demo`: the model sizes, the
diffusion target and the short, time-budgeted training run, at the CPU size, the paper size
and the pipeline-check size (tiny-test). Every number of the recipe is a literal below.

    model = bodiffusion_model(size="cpu")                  # DiT 2 x 160, 855k parameters
    cfg = experiment_config(model, name="bodiffusion", data_root=None, budget_s=180.0)
"""

from __future__ import annotations

import dataclasses
import os

from bodiff_jax.config import DataConfig, ExperimentConfig, TrainConfig
from bodiff_jax.data.augment import AugmentConfig
from bodiff_jax.diffusion.schedule import DiffusionConfig
from bodiff_jax.models import AvatarPoserConfig, DiTConfig

__all__ = [
    "AVATARPOSER_LABELS",
    "AVATARPOSER_VARIANTS",
    "CPU_DIT_WIDTH",
    "RECIPE_AUGMENT",
    "TINY_TEST_STEPS",
    "avatarposer_model",
    "bodiffusion_model",
    "diffusion_config",
    "experiment_config",
]

TINY_TEST_STEPS = 2  # optimizer steps a model in --tiny-test mode
CPU_DIT_WIDTH = 160
# The recipe's training-window augmentation (experiment_config(augment=True)); off by default.
# Measured (docs/synthetic_data.md, 150 s a model, sit_stand held out, AMD EPYC idle): it
# helps BoDiffusion (test MPJPE 5.04 -> 4.73 cm, held-out 5.17 -> 4.78) and hurts AvatarPoser
# (5.45 -> 6.00; the host-side work also cost it 12% of its steps), one run each: not yet a
# default for the demo, where both models get the same recipe. Why these values:
# - yaw: the task has no preferred heading (the sparse signal is in the world frame, and a
#   user may face any way), so every heading about the vertical is as likely as another;
# - mirror 0.5: left and right are equally likely (the SMPL skeleton is left/right symmetric
#   to within a few millimetres), so half the windows are mirrored;
# - stretch 0.8-1.25 (log-uniform, symmetric about 1): people do the same motion up to a
#   quarter faster or slower; much wider would make gaits and gestures no one makes;
# - tracker noise 5 mm, 1 deg: of the order of the jitter of consumer VR headsets and
#   controllers (millimetres, about a degree), small beside the 5 cm errors of the models;
# - dropouts in 0.1 of the windows, 3-12 frames (50-200 ms at 60 fps): brief losses of a
#   controller (a hand leaving an inside-out headset's view), which the model should bridge
#   rather than follow; rare enough that most windows stay clean.
RECIPE_AUGMENT = AugmentConfig(yaw=True, mirror_prob=0.5, stretch=(0.8, 1.25),
                               pos_noise_m=0.005, rot_noise_deg=1.0, dropout_prob=0.1,
                               dropout_frames=(3, 12))


def bodiffusion_model(*, size: str = "cpu", window: int = 41, tiny_test: bool = False):
    """DiT denoiser config: tiny-test 32 x 1, cpu 160 x 2 (4 heads, 855k parameters), paper
    the official 12 x 384.

    The CPU size is not DiTConfig.tiny() (width 64): each frame is one token, so the residual
    stream must carry the frame's 22 x 6 = 132 noise values to predict them; at width 64 the
    eps MSE floors near 1 - 64/132 = 0.52 at every t and sampling never improves (measured).
    Width 160 trains to an MSE of 0.03 in 800 steps.
    The CPU and tiny-test sizes have no learned variance (learn_sigma=False, 6 output channels):
    see diffusion_config.
    """
    if tiny_test:
        return DiTConfig(width=32, depth=1, heads=2, window=window, learn_sigma=False)
    if size == "paper":
        return dataclasses.replace(DiTConfig.official(), window=window)
    return DiTConfig(width=CPU_DIT_WIDTH, depth=2, heads=4, window=window, learn_sigma=False)


AVATARPOSER_VARIANTS = ("single_frame", "sequence", "large")
AVATARPOSER_LABELS = {"single_frame": "AvatarPoser, single frames",
                      "sequence": "AvatarPoser, predicting sequences",
                      "large": "AvatarPoser-Large"}


def avatarposer_model(variant: str = "single_frame", *, size: str = "cpu", window: int = 41,
                      tiny_test: bool = False):
    """AvatarPoser config of a variant (single_frame | sequence | large) at a size.

    cpu: D 64, 2 layers, FFN 256 (Large: D 128, 4 layers, FFN 512, about 6x the parameters,
    as the paper's Large is about 5.5x its base); paper: the published sizes; tiny-test:
    AvatarPoserConfig.tiny() (Large: 2 layers).
    """
    if variant not in AVATARPOSER_VARIANTS:
        raise ValueError(f"AvatarPoser variant must be one of {AVATARPOSER_VARIANTS}, got "
                         f"{variant!r}")
    predict = "sequence" if variant == "sequence" else "last"
    if tiny_test:
        return AvatarPoserConfig.tiny(window=window, predict=predict,
                                      **({"layers": 2} if variant == "large" else {}))
    if size == "paper":
        base = AvatarPoserConfig.large() if variant == "large" else AvatarPoserConfig()
        return dataclasses.replace(base, window=window, predict=predict)
    if variant == "large":
        return AvatarPoserConfig(embed=128, layers=4, heads=8, ffn=512, head_hidden=128,
                                 window=window, predict=predict)
    return AvatarPoserConfig(embed=64, layers=2, heads=4, ffn=256, head_hidden=64,
                             window=window, predict=predict)


def diffusion_config(*, size: str = "cpu", predict: str | None = None):
    """The diffusion process: official (eps prediction, learned variance) at the paper size.

    CPU size: x0 prediction with a FIXED variance (MSE only, no vb term). Measured on the
    synthetic set (demo DiT 160 x 2, 600 steps of batch 64, 8 test clips of 240 frames, official
    50-step sampler; 2-core AMD EPYC):
    - x0 + learned variance (the previous recipe): MPJPE 7.74 cm, MPJRE 4.98 deg, H-PE 12.6 cm,
      jitter 0.18 km/s^3; x0 MSE 0.0111 at t = 0 against 0.0067 at t = 100: the vb term's KL
      at small t (posterior variance ~1e-4) amplifies the x0 error by coef1^2 / var and its
      gradient through the learned-variance channels swamps the shared trunk there, so the
      sampler's last network call (t = 0) was the model's worst; more training made it worse;
    - x0, fixed variance: 4.91 cm, 3.22 deg, H-PE 8.28 cm, jitter 0.23; x0 MSE flat in t
      (0.0052 at every t), 2x lower than above at t >= 20 and at t = 0;
    - v prediction, fixed variance: 13.29 cm, 8.23 deg, jitter 1.35 (exact at small t, but
      its large-t estimates (MSE 0.014 at t = 999) lead the chain astray at this budget);
    - eps (official): 47-69 cm at this budget (its x0 estimate at t = 999 amplifies the eps
      error by 1 / sqrt(abar) ~ 156).
    The official 50-step sampler adds no noise, so the learned variance is never used by the
    default sampler anyway. With x0 prediction the samplers end on the x0 estimate of the
    last step before t = 0 (StepOptions.final_estimate).
    Window fusion at the CPU size: "taper" (Hann-weighted per-step average). The demo's DiT on
    the real test split (20 clips of 240 frames, 50 steps, raw samples): jitter 0.676 ->
    0.579 km/s^3 (ground truth 0.509), MPJPE 9.18 -> 9.20 cm, MPJRE 6.07 -> 6.07 deg; stride
    10 instead of 20 changes nothing more. The paper size keeps the official "step".
    """
    if size == "paper":
        return DiffusionConfig(predict=predict or "eps")
    return DiffusionConfig(predict=predict or "x0", learn_sigma=False, fusion="taper")


def experiment_config(model, *, name: str, data_root: str | os.PathLike | None,
                      budget_s: float | None, size: str = "cpu", tiny_test: bool = False,
                      batch_size: int | None = None, lr: float | None = None, seed: int = 0,
                      predict: str | None = None, train_steps: int | None = None,
                      augment: bool | AugmentConfig = False):
    """A training config for a short, time-budgeted run.

    cpu: AdamW lr 1e-3, batch 64, warm-up (100 steps, at most a tenth of the budget's steps),
    cosine decay to 0 over the steps the time budget fits (see train: the schedule is laid
    over the budget once the step time is measured), clip 1, EMA 0.99 (a short run: the EMA
    must forget its initialisation within a few hundred steps); paper size:
    lr 1e-4, batch 256. No periodic evaluation; one checkpoint at the end.
    tiny_test: TINY_TEST_STEPS steps of batch 4. train_steps: exactly that many steps, no
    time budget. augment: augment the training windows, True = RECIPE_AUGMENT, or an
    AugmentConfig (default off: the windows as prepared).

    What the levers gave at the CPU size (2-core AMD EPYC, synthetic test split, 40 clips):
    the prediction target and the variance: see diffusion_config (x0 with a fixed variance
    wins); training time (docs/learning_curves.md): BoDiffusion MPJPE 5.66 / 4.69 / 4.31 /
    4.09 / 4.09 cm after 1 / 2.5 / 5 / 10 / 17.5 min, ahead of AvatarPoser at every mark, a
    plateau after 10 min at 2 x 160; post-processing at sampling time (not part of this
    config): the 1-frame Gaussian filter (bodiff_jax.inference.smoothing: jitter 0.22 -> 0.09 km/s^3,
    MPJPE unchanged) and the tracker fit (H-PE 8 -> 0.02 cm, MPJPE 4.9 -> 3.8). Not measured
    at this size: min-SNR weighting, auxiliary FK losses, width / depth / heads, lr / batch /
    EMA sweeps.
    Precision: the CPU size trains with compute_dtype "auto" (bfloat16 GEMM operands for the
    DiT where the CPU has AVX512-BF16 / AMX-BF16 or on a GPU, float32 elsewhere); the paper
    size stays float32, as the published model was trained.
    """
    if augment is True:
        augment = RECIPE_AUGMENT
    elif augment is False or augment is None:
        augment = AugmentConfig()
    elif not isinstance(augment, AugmentConfig):
        raise TypeError(f"augment must be a bool or an AugmentConfig, got {augment!r}")
    window = model.window
    if tiny_test:
        train = TrainConfig(lr=1e-3, lr_scale_by_devices=False, batch_size=batch_size or 4,
                            ema_decay=0.9, num_steps=TINY_TEST_STEPS, log_every=1,
                            eval_every=0, ckpt_every=0, keep_checkpoints=1, val_batches=0,
                            seed=seed, progress_bar=False)
    else:
        paper = size == "paper"
        train = TrainConfig(
            lr=lr or (1e-4 if paper else 1e-3), lr_scale_by_devices=False,
            batch_size=batch_size or (256 if paper else 64), ema_decay=0.99,
            warmup_steps=100, lr_schedule="constant" if paper else "cosine", grad_clip=1.0,
            num_steps=train_steps or 1_000_000, log_every=50, eval_every=0, ckpt_every=0,
            keep_checkpoints=1, val_batches=0, seed=seed,
            time_budget_s=None if train_steps else budget_s,
            compute_dtype="float32" if paper else "auto")
    return ExperimentConfig(name=name, model=model,
                            diffusion=diffusion_config(size=size, predict=predict),
                            data=DataConfig(root=str(data_root) if data_root else None,
                                            window=window, augment=augment),
                            train=train)
