"""The whole critical-mass study into one directory, what ``quadload critical-mass`` runs: the simulated
surface of every controller (CSV rewritten after each, then both surface figures), the Fig. 12 experiment,
and optionally the in-flight load drops, each stage's summary printed as it finishes, on a plant preset
(default the paper's ideal vehicle)."""

from __future__ import annotations

import json
import math
import os

from ..io import atomic_write
from ..missions.square import square_mission
from ..presets import PlantPreset

from .drops import RECOVERY_COLUMNS, drop_sweep
from .evaluate import Criterion
from .fig12 import FIG12_COLUMNS, fig12_experiment
from .plots import plot_fig12, plot_recovery, plot_surface_lines, plot_surfaces
from .report import print_fig12, print_recovery, print_surface_summary, write_table
from .surface import MISSION_COLUMNS, SURFACE_COLUMNS, simulated_surface, surface_rows


def run_study(controllers: dict, out, thrusts, accels, *, method: str = "bisect", m_range=None, n_mass: int = 24,
              iters: int = 6, n_probe: int = 10, hold_time: float = 10.0, crit: Criterion = Criterion(),
              unlimited: bool = True, fig12: bool = True, fig12_duration: float = 75.0, drop_times=None,
              drop_masses=None, dt: float = 1e-3, dtype=None, plant: PlantPreset | None = None, seed: int = 0,
              settle_time: float = 0.0, direction: str = "x", drop_kind: str = "drop", mission=None,
              stability=None) -> list:
    """Run the study and write its files into the existing directory ``out``.

    Args:
      controllers: name -> (Controller, gains).
      thrusts, accels, method, m_range, n_mass, iters, n_probe, hold_time, crit, unlimited: the search,
        as :func:`~quadload_jax.critical_mass.surface.simulated_surface`.
      fig12, fig12_duration: run :func:`~quadload_jax.critical_mass.fig12.fig12_experiment` for that long, s.
      drop_times, drop_masses: with both given, :func:`~quadload_jax.critical_mass.drops.drop_sweep` over
        them (s, kg) on the square mission.
      dt: physics step, s.  dtype: of the plant parameters and missions.
      plant: the plant preset of every stage (None: the paper's ideal vehicle); another preset is also
        written to ``plant.json`` (with ``seed`` and ``settle_time``).  seed: every run's key is
        ``jax.random.PRNGKey(seed)`` (the same noise sequence in every cell and run).
      settle_time: hover before every mission, s (the surfaces' and Fig. 12's windows and the drop times
        are mission time).
      direction: of the surfaces' one-edge mission (``'x'``, ``'down'`` or ``'up'``).
      drop_kind: ``'drop'`` (the mass falls to 5 g) or ``'release'`` (the cable is detached; a hybrid or
        elastic cable), :func:`~quadload_jax.critical_mass.drops.drop_sweep`'s ``kind``.
      mission: a :class:`~quadload_jax.critical_mass.evaluate.SurfaceMission`: the surfaces fly it scaled to
        each acceleration instead of the one edge (columns ``mission``, ``mission_scale`` added); Fig. 12
        and the drops fly their own missions.
      stability: ``f(name, Surface) -> Surface`` adding each surface's ``stability`` columns (the command's:
        :func:`quadload_jax.stability.limits.with_stability`; None: not computed).

    Returns:
      the paths written, in order (``critical_mass_surface.csv`` once per controller): ``plant.json`` for
      a preset other than the paper's, the surface CSV and PNGs, ``fig12.csv``/``.png``,
      ``recovery.csv``/``.png``.
    """
    written = []
    if plant is not None and plant.name != "paper":
        desc = {"plant": plant._asdict(), "seed": int(seed), "settle_time_s": float(settle_time)}
        desc["plant"]["motor_rate_max"] = None if math.isinf(plant.motor_rate_max) else plant.motor_rate_max
        written.append(atomic_write(os.path.join(out, "plant.json"), json.dumps(desc, indent=2) + "\n"))
    pk = dict(plant=plant, seed=seed)
    surfaces = []
    for name, (ctrl, gains) in controllers.items():
        surfaces.append(simulated_surface(ctrl, gains, thrusts, accels, name=name, method=method, m_range=m_range,
                                          n_mass=n_mass, iters=iters, n_probe=n_probe, hold_time=hold_time,
                                          crit=crit, dt=dt, dtype=dtype, verbose=True, unlimited=unlimited,
                                          settle_time=settle_time, direction=direction, mission=mission, **pk))
        if stability is not None:
            surfaces[-1] = stability(name, surfaces[-1])
        written.append(write_table(os.path.join(out, "critical_mass_surface.csv"), surface_rows(surfaces),
                                   SURFACE_COLUMNS + (MISSION_COLUMNS if mission is not None else ())))
    print_surface_summary(surfaces)
    written.append(plot_surfaces(surfaces, os.path.join(out, "critical_mass_surface.png")))
    written.append(plot_surface_lines(surfaces, os.path.join(out, "critical_mass_lines.png")))
    if fig12:
        rows, logs = fig12_experiment(controllers, duration=fig12_duration, dt=dt, dtype=dtype,
                                      settle_time=settle_time, **pk)
        written.append(write_table(os.path.join(out, "fig12.csv"), rows, FIG12_COLUMNS))
        written.append(plot_fig12(rows, logs, os.path.join(out, "fig12.png")))
        print_fig12(rows)
    if drop_times is not None and drop_masses is not None:
        mission = square_mission(dtype=dtype, settle_time=settle_time) if settle_time > 0 else None
        rows, logs, meta = drop_sweep(controllers, drop_times, drop_masses, mission=mission, dt=dt, dtype=dtype,
                                      kind=drop_kind,
                                      **pk)
        written.append(write_table(os.path.join(out, "recovery.csv"), rows, RECOVERY_COLUMNS))
        written.append(plot_recovery(rows, logs, meta, os.path.join(out, "recovery.png")))
        print_recovery(rows)
    return written

