"""A CPU-sized BoDiffusion that visibly learns on the bundled synthetic set in minutes.

DiT 2 x 128 (4 heads, 0.58 M parameters), batch 64, W = 41, AdamW lr 1e-3 with 200 warmup
steps and cosine decay, gradient clip 1.0, EMA 0.999 (with EMA warm-up), up to 20k steps or
10 minutes, whichever comes first; x0 prediction with a fixed variance
(DiffusionConfig(predict="x0", learn_sigma=False)). The official config keeps eps so that
official weights load. Why width 128 and x0: docs/design_notes.md.

    bodiff train --config tiny --workdir runs/tiny
    bodiff train --config tiny --workdir runs/tiny_short --train.time-budget-s 120

Expected on 2 CPU cores: the first step with compilation in 10-40 s, a validation loss near
0.01 after 150 s. The synthetic set is generated and prepared on first use (cached under
~/.cache/bodiff_jax).
"""

from bodiff_jax.config import DataConfig, ExperimentConfig, TrainConfig
from bodiff_jax.diffusion.schedule import DiffusionConfig
from bodiff_jax.models import DiTConfig

CONFIG = ExperimentConfig(
    name="tiny",
    model=DiTConfig(width=128, depth=2, heads=4, learn_sigma=False),
    diffusion=DiffusionConfig(predict="x0", learn_sigma=False),
    data=DataConfig(root=None, window=41),
    train=TrainConfig(
        lr=1e-3,
        lr_scale_by_devices=False,
        batch_size=64,
        ema_decay=0.999,
        ema_warmup=True,
        warmup_steps=200,
        lr_schedule="cosine",
        grad_clip=1.0,
        num_steps=20_000,
        log_every=50,
        eval_every=500,
        ckpt_every=1_000,
        keep_checkpoints=3,
        val_batches=4,
        eval_sample_frames=81,
        eval_sample_steps=10,
        time_budget_s=600.0,
    ),
)
