import sys

from bodiff_jax.cli import main

sys.exit(main())
