"""The small sweep whose trajectories tests/test_save_logs.py and tests/test_viewer.py read: PD on eight load
masses for 1 s in chunks of two (the grid, duration and chunk size of tests/test_sweep_faults.py's sweep, so
a session compiles the plain program once)."""

from quadload_jax.cli import main

SWEEP = ["--controllers", "pd", "--masses", "0.1:0.4:8", "--duration", "1", "--chunk-size", "2", "--no-progress"]
#: Members of the sweep, and its chunks.
N_MEMBERS, CHUNKS = 8, ("pd-000000", "pd-000001", "pd-000002", "pd-000003")


def run_sweep(out, *extra) -> int:
    """``quadload sweep`` of :data:`SWEEP` into ``out`` with the options ``extra``; its exit code."""
    return main(["sweep", *SWEEP, "--out", str(out), *map(str, extra)])
