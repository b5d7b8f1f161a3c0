"""``python -m quadload_jax.tune OPTIONS``: the same as ``quadload tune OPTIONS``."""

import sys

from quadload_jax.cli import standalone_main

if __name__ == "__main__":
    sys.exit(standalone_main("tune"))
