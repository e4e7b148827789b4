"""The BoDiffusion of `bodiff demo`: the CPU recipe's DiT 2 x 160 (855k parameters), x0
prediction with a fixed variance, tapered window fusion, AdamW lr 1e-3, batch 64, cosine decay
over the steps a 150 s budget fits (bodiff_jax.configs.recipes).

    bodiff train --config demo_bodiffusion --workdir runs/demo_bodiffusion
    bodiff train --config demo_bodiffusion --workdir runs/db --data DATA --budget-s 600

Without --data it trains on the bundled synthetic set (the demo trains on the bundled
real-motion set: `bodiff prepare --real --out DATA` makes it).
"""

from bodiff_jax.configs import recipes

CONFIG = recipes.experiment_config(recipes.bodiffusion_model(size="cpu"),
                                   name="demo_bodiffusion", data_root=None, budget_s=150.0)
