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
from bodiff_jax.models.unet import UNetConfig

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
# Yaw about the vertical, mirroring half the windows, time stretch 0.8-1.25 (log-uniform),
# tracker noise 5 mm / 1 deg, dropouts of 3-12 frames in a tenth of the windows; why these
# values and why off: docs/design_notes.md.
RECIPE_AUGMENT = AugmentConfig(yaw=True, mirror_prob=0.5, stretch=(0.8, 1.25),
                               pos_noise_m=0.005, rot_noise_deg=1.0, dropout_prob=0.1,
                               dropout_frames=(3, 12))


def bodiffusion_model(*, size: str = "cpu", window: int = 41, tiny_test: bool = False):
    """DiT denoiser config: tiny-test 32 x 1, cpu 160 x 2 (4 heads, 855k parameters), paper
    the official 12 x 384; window W frames.

    The CPU and tiny-test sizes have no learned variance (learn_sigma=False, 6 output channels):
    see diffusion_config. Why width 160: docs/design_notes.md.
    """
    if tiny_test:
        return DiTConfig(width=32, depth=1, heads=2, window=window, learn_sigma=False)
    if size == "paper":
        return dataclasses.replace(DiTConfig.official(), window=window)
    return DiTConfig(width=CPU_DIT_WIDTH, depth=2, heads=4, window=window, learn_sigma=False)


def unet_model(*, size: str = "cpu", window: int = 41, tiny_test: bool = False):
    """UNet denoiser config (the BoDiffusion-UNet ablation): paper size UNetConfig() (21.7 M
    parameters, like the official DiT), the CPU size with base 12 channels (0.78 M beside the
    CPU DiT's 0.85 M), x0 prediction without learned variance as the CPU DiT."""
    if size == "paper":
        return UNetConfig(window=window)
    base = 8 if tiny_test else 12
    return UNetConfig(window=window, base_channels=base, norm_groups=4,
                      num_head_channels=base, learn_sigma=False)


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
    """The diffusion process: official (eps prediction, learned variance, "step" window
    fusion) at the paper size; at the CPU size x0 prediction with a FIXED variance (MSE only,
    no vb term) and the "taper" window fusion (Hann-weighted per-step average). predict
    overrides the target. With x0 prediction the samplers end on the x0 estimate of the last
    step before t = 0 (StepOptions.final_estimate). The measurements behind each choice:
    docs/design_notes.md.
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

    Precision: the CPU size trains with compute_dtype "auto" (bfloat16 GEMM operands for the
    DiT where the CPU has AVX512-BF16 / AMX-BF16 or on a GPU, float32 elsewhere); the paper
    size stays float32, as the published model was trained. What each lever gave at the CPU
    size: docs/design_notes.md.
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
