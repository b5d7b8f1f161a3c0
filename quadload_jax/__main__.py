"""``python -m quadload_jax COMMAND OPTIONS``: the same as ``quadload COMMAND OPTIONS``."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
