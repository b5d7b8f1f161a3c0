"""Dense sweeps that scale: any controller over grids of load mass, cable length, thrust limit, gain
scalings and, on the realistic plant, motor time constant, wind speed, noise scale and seeds, run as
batched chunks that are written as they finish and can be resumed (docs/sweeps.md).

The modules, in the order a sweep uses them:

* :mod:`~quadload_jax.sweep.grid`: value specs, the Cartesian grid and its stable member ids;
* :mod:`~quadload_jax.sweep.spec`: :class:`SweepSpec` (what is computed, plain JSON) and the columns;
* :mod:`~quadload_jax.sweep.folder`: the folder's files (names, the lock, chunk files checked);
  :mod:`~quadload_jax.sweep.store`: the manifest, the chunk writes and the merge into results.csv;
  :mod:`~quadload_jax.sweep.logs`: the chunks' saved trajectories (``--save-logs``);
* :mod:`~quadload_jax.sweep.sizing`: devices, memory and batch shapes; :mod:`~quadload_jax.sweep.runner`:
  chunks sharded over the local devices; :mod:`~quadload_jax.sweep.local`: the local runner;
  :mod:`~quadload_jax.sweep.ray`: the same chunks as Ray tasks;
* :mod:`~quadload_jax.sweep.progress`: the progress bar; :mod:`~quadload_jax.sweep.driver`:
  :func:`run_sweep`; :mod:`~quadload_jax.sweep.report`: tables, summary, the seeds summary, figures.

``quadload sweep`` (:mod:`quadload_jax.commands.sweep`) builds the spec from the command line;
``python -m quadload_jax.sweep`` is the same command.

``quadload_jax.sweep`` also re-exports the batch API (:func:`get_controller`, :func:`run_batch`,
:func:`sweep_load_masses`, ...; defined in :mod:`quadload_jax.simulation.batch`, :mod:`quadload_jax.controllers.registry`
and :mod:`quadload_jax.paper`), which scripts import from here.
"""

from ..simulation.batch import BatchResult, batch_params, hover_states, run_batch, slice_log, sweep_load_masses
from ..controllers.registry import controller_family, controller_names, get_controller, with_load_estimate
from ..paper import PAPER_MASSES
from .driver import run_sweep
from .grid import Axis, Grid, GridError, make_grid, parse_gain_scale, parse_nonnegative, parse_values, seed_values
from .progress import Progress
from .report import (describe, figure_member, is_table_grid, print_report, print_seeds_table, print_sweep_summary,
                     seeds_summary, write_figures)
from .runner import ChunkResult, ChunkRunner, auto_batch_shape, local_devices
from .spec import SweepSpec, columns
from .store import SweepError, merge, read_manifest

__all__ = [
    # the sweep
    "Axis", "ChunkResult", "ChunkRunner", "Grid", "GridError", "Progress", "SweepError", "SweepSpec",
    "auto_batch_shape", "columns", "describe", "figure_member", "is_table_grid", "local_devices", "make_grid",
    "merge", "parse_gain_scale", "parse_nonnegative", "parse_values", "print_report", "print_seeds_table",
    "print_sweep_summary", "read_manifest", "run_sweep", "seed_values", "seeds_summary", "write_figures",
    # batch names kept where users import them
    "BatchResult", "PAPER_MASSES", "batch_params", "controller_family", "controller_names", "get_controller",
    "hover_states", "run_batch", "slice_log", "sweep_load_masses", "with_load_estimate",
]
