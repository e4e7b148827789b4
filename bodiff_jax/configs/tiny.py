"""A CPU-sized BoDiffusion that visibly learns on the bundled synthetic set in minutes.

DiT 2 x 128 (4 heads, 0.58 M parameters), batch 64, W = 41, AdamW lr 1e-3 with 200 warmup
steps and cosine decay, gradient clip 1.0, EMA 0.999 (with EMA warm-up), up to 20k steps or
10 minutes, whichever comes first. The width is 128, not DiTConfig.tiny()'s 64: a frame token
must carry the 132 noise values (22 joints x 6) it predicts, and below ~132 the MSE stalls.

    bodiff train --config tiny --workdir runs/tiny
    bodiff train --config tiny --workdir runs/tiny_short --train.time-budget-s 120

Prediction target: x0 with a fixed variance (DiffusionConfig(predict="x0", learn_sigma=False);
the learned-variance vb term made the t = 0 prediction the worst, see
bodiff_jax.configs.recipes.diffusion_config), not the official eps. With eps, the
x0 estimate at large t amplifies the eps error by 1 / sqrt(abar_t) (~156 at t = 999), and a
few minutes of CPU training leave samples unusable: measured on the synthetic set, eps
prediction gave a sampled MPJPE (10 DDIM steps, one validation clip) of 69 cm after 846
steps at width 128 and 47 cm after 301 steps at width 256, while x0 prediction gave 5.3 cm
after 701 steps (150 s). The official config keeps eps so that official weights load.

Measured (2-core AMD EPYC shared with other jobs): first step with compilation 10-40 s,
then 1.3-4.7 steps/s depending on the load; validation loss 0.009 after 150 s.
The synthetic set is generated and prepared on first use (cached under ~/.cache/bodiff_jax).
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
