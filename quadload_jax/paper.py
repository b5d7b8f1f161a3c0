"""The paper's three-controller comparison (Tables 3 and 4, Figs. 5-11), regenerated in batched runs.

Zhou, Zhang, Zhang and Liu, "Stabilization and Trajectory Control of a Quadrotor with Uncertain Suspended
Load": its load masses, its Tables 3 and 4, and the results row every comparison writes.
``run_comparison`` runs one jitted, vmapped scan per controller over all load masses, writes
``results.csv`` (one row per controller x mass) and ``results.json``, prints our tables beside the
paper's, and optionally writes the figures (the 0.3 kg case for the time plots).  The sweep
(:mod:`quadload_jax.sweep`) writes the same columns, built by the same :func:`result_fields`.
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from .model import plant
from .simulation.batch import slice_log, sweep_load_masses
from .controllers.registry import controller_family
from .io import atomic_write, csv_text
from .simulation.metrics import METRIC_NAMES

#: The paper's eleven load masses, kg (Sec. 4.1).
PAPER_MASSES = (0.005, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5)

#: Table 3: e_max (m) per load mass, for PD, SMC, MPC.
PAPER_TABLE3 = {
    0.005: (0.0500, 0.0387, 0.0163), 0.05: (0.0501, 0.0389, 0.0164), 0.1: (0.0502, 0.0390, 0.0166),
    0.15: (0.0503, 0.0392, 0.0167), 0.2: (0.0504, 0.0393, 0.0168), 0.25: (0.0505, 0.0395, 0.0170),
    0.3: (0.0506, 0.0396, 0.0171), 0.35: (0.0507, 0.0397, 0.0173), 0.4: (0.0508, 0.0398, 0.0174),
    0.45: (0.0509, 0.0399, 0.0175), 0.5: (0.0510, 0.0401, 0.0177),
}
#: Table 4: (Phi_max deg, t_smax s) per load mass, for PD, SMC, MPC (its Phi_max is the roll angle).
PAPER_TABLE4 = {
    0.005: ((1.58, 5.25), (1.63, 2.51), (3.51, 2.73)), 0.05: ((1.75, 8.52), (1.65, 4.91), (3.52, 2.73)),
    0.1: ((1.78, 9.08), (1.66, 5.53), (3.55, 2.73)), 0.15: ((1.95, 9.73), (1.66, 5.71), (3.57, 2.73)),
    0.2: ((2.06, 9.88), (1.67, 5.77), (3.59, 2.73)), 0.25: ((2.16, 10.52), (1.68, 6.22), (3.61, 2.73)),
    0.3: ((2.32, 10.96), (1.69, 6.24), (3.63, 2.73)), 0.35: ((2.73, 11.07), (1.70, 6.62), (3.65, 2.73)),
    0.4: ((3.00, 12.86), (1.71, 6.89), (3.67, 2.73)), 0.45: ((3.02, 13.57), (1.71, 7.53), (3.69, 2.73)),
    0.5: ((3.29, 13.76), (1.73, 8.16), (3.72, 2.73)),
}
_PAPER_INDEX = {"pd": 0, "smc": 1, "mpc": 2}

#: Columns of the comparison's results.csv (the sweep's adds member_id and its grid columns).  phi_max_deg is
#: max |roll|; theta_max_deg (max |pitch|) and t_smax_roll_s / t_smax_pitch_s follow among the other metrics
#: (:data:`~quadload_jax.simulation.metrics.METRIC_NAMES` order; new metrics are appended at the end).
CSV_COLUMNS = ("controller", "load_mass_kg", "load_estimate", "e_max_m", "phi_max_deg", "t_smax_s", "status",
               "status_text") + tuple(m for m in METRIC_NAMES if m not in ("e_max_m", "phi_max_deg", "t_smax_s"))


def result_fields(metrics: dict, status, *, load_estimate: str) -> list:
    """The results columns of each run of a batch besides its controller and plant values: ``load_estimate``,
    ``status`` (int bitmask), ``status_text`` and every metric of :data:`~quadload_jax.simulation.metrics.METRIC_NAMES`
    (Python floats, exact), in :data:`CSV_COLUMNS` order.

    Args:
      metrics: metric name -> (B,) array.  status: (B,) int array.  load_estimate: ``'none'`` or ``'true'``.
    """
    status = np.asarray(status)
    values = {k: np.asarray(metrics[k]) for k in METRIC_NAMES}
    rows = []
    for i in range(status.shape[0]):
        s = int(status[i])
        row = {"load_estimate": load_estimate, "status": s, "status_text": plant.describe_status(s)}
        row.update({k: float(values[k][i]) for k in METRIC_NAMES})
        rows.append(row)
    return rows


def _paper_value(table, mass, ctrl):
    ctrl = controller_family(ctrl)
    key = min(table, key=lambda m: abs(m - mass))
    if abs(key - mass) > 1e-9 or ctrl not in _PAPER_INDEX:
        return None
    return table[key][_PAPER_INDEX[ctrl]]


def _fmt(v, spec):
    return format(v, spec) if v is not None else "-"


def _print_rows(masses, ctrls, by, paper_table, cells_of, width: int, file) -> None:
    """One table row per load mass: ``cells_of(row, paper value)`` for each controller, right-aligned in ``width``."""
    for m in masses:
        cells = [x for c in ctrls for x in cells_of(by[(c, m)], _paper_value(paper_table, m, c))]
        print(f"  {m:8.4g} " + "".join(f"{x:>{width}s}" for x in cells), file=file)


def print_tables(rows, file=None):
    """Tables 3 and 4, ours beside the paper's (paper values only for the paper's masses), then our own:
    altitude error and relative-tilt settling; t_smax per axis and the load-swing metrics.  Table 4 shows
    both tilt axes (Phi_max roll, Theta_max pitch).  A '!' marks a run with a fatal status bit (its numbers
    are not valid)."""
    file = sys.stdout if file is None else file
    ctrls = list(dict.fromkeys(r["controller"] for r in rows))
    masses = sorted({r["load_mass_kg"] for r in rows})
    by = {(r["controller"], r["load_mass_kg"]): r for r in rows}
    bad = lambda r: "!" if r["status"] & plant.STATUS_FATAL else " "  # noqa: E731
    print("\nTable 3: maximum horizontal tracking error e_max (mm), ours | paper", file=file)
    print("  m_L (kg) " + "".join(f"{c:>22s}" for c in ctrls), file=file)

    def e_max_cells(r, paper):
        return [f"{r['e_max_m'] * 1e3:10.2f}{bad(r)}| {_fmt(paper and paper * 1e3, '6.1f'):>6s}"]

    _print_rows(masses, ctrls, by, PAPER_TABLE3, e_max_cells, 22, file)
    print("\nTable 4: Phi_max = max |roll| and Theta_max = max |pitch| (deg), t_smax (s, paper's definition, the\n"
          "largest over the roll and the pitch episodes), ours | paper (the paper's Phi_max is roll; no pitch given)",
          file=file)
    heads = ("Phi_max (roll)", "Theta_max (pitch)", "t_smax")
    print("  m_L (kg) " + "".join(f"{c:>54s}" for c in ctrls), file=file)
    print("           " + "".join(f"{h:>18s}" for _ in ctrls for h in heads), file=file)

    def attitude_cells(r, paper):
        return [f"{r['phi_max_deg']:8.3f}{bad(r)}| {_fmt(paper and paper[0], '5.2f'):>5s}",
                f"{r['theta_max_deg']:8.3f}{bad(r)}| {'-':>5s}",
                f"{r['t_smax_s']:8.2f}{bad(r)}| {_fmt(paper and paper[1], '5.2f'):>5s}"]

    _print_rows(masses, ctrls, by, PAPER_TABLE4, attitude_cells, 18, file)
    _ours_table(
        "Also (ours only): altitude error e_max_z (mm) and t_settle_rel (s, relative-tilt settling, docs/model.md)",
        (("e_z", "e_max_z_m", 1e3, ".1f"), ("t_rel", "t_settle_rel_s", 1.0, ".2f")), ctrls, masses, by, bad, file)
    _ours_table(
        "Per axis and load swing (ours only): t_smax of the roll (t_s roll) and of the pitch (t_s pitch) episodes\n"
        "(s), swing angle RMS (deg), load-swing settling t_swing (s, docs/model.md)",
        (("t_s roll", "t_smax_roll_s", 1.0, ".2f"), ("t_s pitch", "t_smax_pitch_s", 1.0, ".2f"),
         ("swing_rms", "swing_rms_deg", 1.0, ".3f"), ("t_swing", "t_swing_settle_s", 1.0, ".2f")),
        ctrls, masses, by, bad, file)


def _ours_table(title, columns, ctrls, masses, by, bad, file):
    """One of our own tables: ``columns`` = (label, row key, scale, format) per controller; a row without the
    key (from an older results file) shows '-'."""
    print("\n" + title, file=file)
    print("  m_L (kg) " + "".join(f"{c + ' ' + label:>18s}" for c in ctrls for label, *_ in columns), file=file)
    for m in masses:
        cells = []
        for c in ctrls:
            r = by[(c, m)]
            for _, key, scale, spec in columns:
                v = r.get(key)
                cells.append(f"{format(v * scale, spec) if v is not None else '-':>17s}{bad(r)}")
        print(f"  {m:8.4g} " + "".join(cells), file=file)


def write_results(rows, out_dir):
    """Write ``rows`` to ``out_dir``/results.csv (:data:`CSV_COLUMNS`, floats to 9 significant digits) and
    results.json (exact), each atomically."""
    atomic_write(os.path.join(out_dir, "results.csv"), csv_text(rows, CSV_COLUMNS, float_format=".9g"))
    atomic_write(os.path.join(out_dir, "results.json"), json.dumps(rows, indent=1))


def run_comparison(controllers, masses, params, mission, configs, out_dir, estimate_load=False, figures=False,
                   band_deg=0.2, figure_mass=0.3, file=None):
    """Run every controller over ``masses`` (one batched call each) and write the results.

    Args:
      controllers: dict name -> (Controller, gains).
      masses: list of load masses, kg.
      params: base :class:`~quadload_jax.model.params.Params` (its load_mass is replaced per member).
      configs: dict name -> SimConfig.
      estimate_load: give each controller the true load mass (else it knows only m_q).
      figures: also write Figs. 5-11 analogues for ``figure_mass`` (nearest mass in the sweep).

    Returns:
      list of row dicts (the CSV rows).
    """
    file = sys.stdout if file is None else file
    rows, logs = [], {}
    i_fig = int(np.argmin(np.abs(np.asarray(masses) - figure_mass)))
    for name, (ctrl, gains) in controllers.items():
        t0 = time.perf_counter()
        res = sweep_load_masses(masses, ctrl, gains, params, mission, configs[name], estimate_load=estimate_load,
                                keep_log=figures, band_deg=band_deg)
        status = np.asarray(res.status)
        elapsed = time.perf_counter() - t0
        n_bad = int(np.sum(status & plant.STATUS_FATAL != 0))
        print(f"[{name}] {len(masses)} closed loops x {configs[name].duration:g} s in {elapsed:.1f} s "
              f"(compile included); {n_bad} with fatal status", file=file, flush=True)
        fields = result_fields(res.metrics, status, load_estimate="true" if estimate_load else "none")
        rows.extend({"controller": name, "load_mass_kg": float(m), **f} for m, f in zip(masses, fields))
        if figures:
            logs[name] = slice_log(res.log, i_fig)
        write_results(rows, out_dir)  # after every controller: an interruption keeps what finished
    print_tables(rows, file=file)
    if figures:
        from .plots import comparison_figures

        paths = comparison_figures(logs, out_dir, float(masses[i_fig]))
        print(f"\nfigures: {', '.join(os.path.basename(p) for p in paths)}", file=file)
    print(f"\nwrote {os.path.join(out_dir, 'results.csv')}", file=file)
    return rows
