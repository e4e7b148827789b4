"""Train from a config: a thin script over `bodiff train` (same options).

    python experiments/train.py --config tiny --workdir runs/tiny --train.num_steps 2000
"""

import sys

from bodiff_jax.commands.train import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
