"""``python -m quadload_jax.sweep OPTIONS``: the same as ``quadload sweep OPTIONS`` (an entry point, on the
command line's floor)."""

import sys

from ..cli import standalone_main

if __name__ == "__main__":
    sys.exit(standalone_main("sweep"))
