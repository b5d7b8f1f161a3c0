"""Outputs of the critical-mass study: its CSV tables (floats with 6 significant digits, ``\\r\\n`` line
ends) and the text summaries printed beside them."""

from __future__ import annotations

import sys

import numpy as np

from ..io import write_csv

#: Float format of every critical-mass CSV table.
FLOAT_FORMAT = ".6g"


def write_table(path, rows, columns=None) -> str:
    """Write dict rows to the CSV file ``path`` atomically, floats with 6 significant digits (``columns``
    default: the first row's keys); returns the absolute path."""
    return write_csv(path, rows, columns, float_format=FLOAT_FORMAT, lineterminator="\r\n")


def print_surface_summary(surfaces, file=None):
    """Text table: simulated m_cm (altitude held) | horizontal only | analytic, per cell."""
    file = file or sys.stdout
    for s in surfaces:
        path = "horizontal only" if s.direction in ("x", "xy") else "path only (3-D)"
        where = (f"; mission {s.mission} (peak reference acceleration a; analytic: the rigid-body thrust bound)"
                 if s.mission is not None else "" if s.direction == "x" else f"; {s.direction} edge")
        print(f"\n[{s.controller}] critical motion mass (kg): simulated (altitude held) / {path} / "
              f"analytic; {s.method}, {s.n_runs} runs, {s.wall_s:.1f} s" + where, file=file)
        print("  U1_max (N) " + "".join(f"{'a = %g' % a:>22s}" for a in s.accels) + f"{'hover':>8s}", file=file)
        for i, u in enumerate(s.thrusts):
            cells = "".join(f"{s.m_cm[i, j]:7.3f}/{s.m_cm_xy[i, j]:6.3f}/{s.analytic[i, j]:6.3f}"
                            for j in range(s.accels.size))
            print(f"  {u:10.3f} {cells}{s.hover[i]:8.3f}", file=file)
        if np.any(np.isfinite(s.m_cm_unlimited)):
            cells = "".join(f"{s.m_cm_unlimited[j]:7.3f}{'+' if np.isnan(s.m_cm_unlimited_upper[j]) else ' '}"
                            f"{'':14s}" for j in range(s.accels.size))
            print(f"  {'no limit':>10s} {cells}   ('+': censored at {s.m_range[1]:.3g} kg)", file=file)
        if s.slack_share is not None and np.any(s.slack_share > 0):
            print(f"  cable went slack (share of probed masses / heaviest such mass, kg; "
                  f"{s.direction if s.mission is None else 'the'} {'edge' if s.mission is None else 'mission'}):",
                  file=file)
            for i, u in enumerate(s.thrusts):
                cells = "".join(f"{s.slack_share[i, j]:13.2f}/{s.slack_mass[i, j]:8.3f}" for j in range(s.accels.size))
                print(f"  {u:10.3f} {cells}", file=file)


def print_fig12(rows, file=None):
    """Text table of the Fig. 12 runs (:func:`~quadload_jax.critical_mass.fig12.fig12_experiment` rows)."""
    file = file or sys.stdout
    print("\nFig. 12 (stage 1, 1 m in 15 s): lag x_ref - x at 15 s, time lag, first reach / arrival (2 cm), sink",
          file=file)
    for r in rows:
        print(f"  {r['controller']:>4s} U1_max {r['u1_max_N']:7.4f} N  m_L {r['load_mass_kg']:.2f} kg  "
              f"lag15 {r['lag_at_15s_m']:+9.4f} m  tlag {r['time_lag_at_15s_s']:5.2f} s  reach "
              f"{r['first_reach_s']:6.2f} s  arrive {r['arrival_s']:6.2f} s  sink {r['max_sink_m']:9.3f} m  "
              f"[{r['status_text']}]", file=file)


def print_recovery(rows, file=None):
    """Text table of the recovery after each load change (:func:`~quadload_jax.critical_mass.drops.drop_sweep`
    rows), the no-change baseline in brackets."""
    file = file or sys.stdout
    print("\nRecovery after the change (baseline without change in brackets)", file=file)
    for r in rows:
        print(f"  {r['controller']:>4s} {r['kind']} {r['load_mass_kg']:.3g} kg at {r['change_time_s']:5.1f} s: "
              f"peak e_xy {r['peak_err_xy_m'] * 1e3:7.2f} ({r['peak_err_xy_m_base'] * 1e3:7.2f}) mm, "
              f"z jump {r['z_jump_m']:6.3f} m, t_settle_z {r['t_settle_z_s']:5.2f} s, "
              f"t_settle_rel {r['t_settle_rel_s']:5.2f} ({r['t_settle_rel_s_base']:5.2f}) s, "
              f"t_smax {r['t_smax_s']:5.2f} ({r['t_smax_s_base']:5.2f}) s", file=file)
