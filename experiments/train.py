"""Train from a config: a thin script over `bodiff train` (same options).

    python experiments/train.py --config tiny --workdir runs/tiny --train.num-steps 2000
"""

import sys

from bodiff_jax.commands.train import main
from bodiff_jax.machine import retain_freed_memory

if __name__ == "__main__":
    retain_freed_memory()  # as `bodiff` does, before JAX starts its threads
    sys.exit(main(sys.argv[1:]))
