"""BoDiffusion-UNet: the UNet denoiser (base 64 channels, 21.7 M parameters with a learned
variance; here 6 output channels) trained with the CPU recipe's diffusion (x0 prediction,
fixed variance) and training run (AdamW lr 1e-3, batch 64, cosine decay over a 150 s budget;
bodiff_jax.configs.recipes).

    bodiff train --config unet --workdir runs/unet --budget-s 600

Without --data it trains on the bundled synthetic set.
"""

from bodiff_jax.configs import recipes
from bodiff_jax.models.unet import UNetConfig

CONFIG = recipes.experiment_config(UNetConfig(learn_sigma=False), name="unet", data_root=None,
                                   budget_s=150.0)
