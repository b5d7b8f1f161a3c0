"""``python -m quadload_jax.bigsweep OPTIONS``: the same as ``quadload sweep OPTIONS``.  The sweep itself is
the package :mod:`quadload_jax.sweep`, whose public names are re-exported here for scripts that import
them from ``quadload_jax.bigsweep``."""

from __future__ import annotations

import sys

from .cli import standalone_main
from .sweep import (Axis, ChunkResult, ChunkRunner, Grid, GridError, Progress, SweepError, SweepSpec,  # noqa: F401
                    auto_batch_shape, columns, figure_member, is_table_grid, make_grid, merge, parse_gain_scale,
                    parse_values, print_report, print_sweep_summary, read_manifest, run_sweep, write_figures)


def main(argv=None) -> int:
    """``quadload sweep`` with ``argv`` (default: the command line); returns the exit code."""
    return standalone_main("sweep", argv)


if __name__ == "__main__":
    sys.exit(main())
