import sys

from bodiff_jax.cli import main

if __name__ == "__main__":  # guard: the synthetic generator's spawn pool re-imports __main__
    sys.exit(main())
