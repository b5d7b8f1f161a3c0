"""Critical motion mass (Sec. 5 of Zhou, Zhang, Zhang and Liu, "Stabilization and Trajectory Control of a
Quadrotor with Uncertain Suspended Load"): the paper's formulas, simulated surfaces beside them, the Fig. 12
experiment, and loads whose mass changes in flight.  Definitions and numbers: ``docs/critical_mass.md``;
the paper's inconsistencies: ``docs/model.md`` (Critical mass).

Modules, lowest first: :mod:`.analytic` (m_cm, a_cm, their inverse, the hover limit, the vertical bound),
:mod:`.criterion` (:class:`Criterion`: when a run meets its mission, :func:`run_summary`), :mod:`.evaluate`
(the scaled one-edge mission or a scaled library mission, batched evaluation of cells),
:mod:`.surface` (the simulated surface search), :mod:`.fig12`, :mod:`.drops` (change schedules, recovery
metrics, drop sweep), :mod:`.plots`, :mod:`.report` (CSV tables, printed summaries), :mod:`.study` (everything into one
directory, as ``quadload critical-mass`` runs it).  Every public name is re-exported here.  Every stage
takes a plant preset (``plant=``, :mod:`quadload_jax.presets`, default the paper's ideal vehicle) and a
``seed`` (every run's key ``jax.random.PRNGKey(seed)``).
"""

from .analytic import (PAPER_ACCEL, critical_acceleration, critical_motion_mass, critical_vertical_mass, hover_limit,
                       thrust_for_critical_mass)
from .criterion import Criterion, run_summary
from .drops import DROP_TIMES, RECOVERY_COLUMNS, RECOVERY_METRICS, change_schedules, drop_sweep, recovery_metrics
from .evaluate import (SurfaceMission, cells_missions, cells_params, evaluate_cells, mission_config, plant_inputs,
                       plant_of, scaled_mission, surface_config, surface_mission)
from .fig12 import FIG12_COLUMNS, fig12_experiment, fig12_mission, fig12_thrust
from .plots import plot_fig12, plot_recovery, plot_surface_lines, plot_surfaces
from .report import FLOAT_FORMAT, print_fig12, print_recovery, print_surface_summary, write_table
from .study import run_study
from .surface import MISSION_COLUMNS, SURFACE_COLUMNS, Surface, mission_bound, simulated_surface, surface_rows

__all__ = [
    "PAPER_ACCEL", "critical_motion_mass", "critical_vertical_mass", "critical_acceleration", "thrust_for_critical_mass", "hover_limit",
    "scaled_mission", "Criterion", "run_summary", "cells_params", "cells_missions", "surface_config",
    "plant_of", "plant_inputs", "SurfaceMission", "surface_mission", "mission_config",
    "evaluate_cells", "Surface", "simulated_surface", "SURFACE_COLUMNS", "MISSION_COLUMNS", "surface_rows",
    "mission_bound",
    "fig12_thrust", "fig12_mission", "FIG12_COLUMNS", "fig12_experiment",
    "change_schedules", "RECOVERY_METRICS", "recovery_metrics", "RECOVERY_COLUMNS", "DROP_TIMES", "drop_sweep",
    "plot_surfaces", "plot_surface_lines", "plot_fig12", "plot_recovery",
    "FLOAT_FORMAT", "write_table", "print_surface_summary", "print_fig12", "print_recovery", "run_study",
]
