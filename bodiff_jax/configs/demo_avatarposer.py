"""The AvatarPoser of `bodiff demo`: the CPU recipe's single-frame AvatarPoser (D 64, 2
layers, FFN 256), AdamW lr 1e-3, batch 64, cosine decay over the steps a 150 s budget fits
(bodiff_jax.configs.recipes).

    bodiff train --config demo_avatarposer --workdir runs/demo_avatarposer

Without --data it trains on the bundled synthetic set.
"""

from bodiff_jax.configs import recipes

CONFIG = recipes.experiment_config(recipes.avatarposer_model("single_frame", size="cpu"),
                                   name="demo_avatarposer", data_root=None, budget_s=150.0)
