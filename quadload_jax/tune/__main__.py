"""``python -m quadload_jax.tune OPTIONS``: the same as ``quadload tune OPTIONS`` (an entry point, on the
command line's floor)."""

import sys

from ..cli import standalone_main

if __name__ == "__main__":
    sys.exit(standalone_main("tune"))
