"""What a finished sweep prints and draws: the paper's Tables 3 and 4 when only the load mass varies (a few
masses; with a ``seed`` axis each cell is the mean over the seeds), else a per-controller summary; with a
``seed`` axis the seeds summary (``seeds_summary.csv`` and a mean +- std table); the Figs. 5-11 analogues
of one member per controller."""

from __future__ import annotations

import sys

import numpy as np

from ..model import plant
from ..simulation.batch import slice_log
from ..simulation.metrics import METRIC_NAMES
from ..paper import print_tables
from .grid import LOAD_MASS, SEED
from .runner import ChunkRunner, local_devices
from .spec import PLANT, SweepSpec, columns

#: Tables are printed when only the load mass varies and there are at most this many masses.
TABLE_MAX_MASSES = 64


def describe(spec: SweepSpec) -> str:
    """One line: the controllers, the grid's axes and the number of closed loops."""
    n = sum(spec.grid.size(c) for c in spec.controllers)
    shape = " x ".join(f"{len(a.values)} {a.name}" for a in spec.grid.axes)
    return f"sweep: {', '.join(spec.controllers)} over {shape} ({n} closed loops of {spec.duration:g} s)"


def is_table_grid(spec: SweepSpec) -> bool:
    """Only the load mass (and the seed) varies, for every controller, and there are few enough masses for
    a table."""
    masses = spec.grid.axis(LOAD_MASS).values
    return len(masses) <= TABLE_MAX_MASSES and all(
        set(spec.grid.varied(c)) <= {LOAD_MASS, SEED} for c in spec.controllers)


# --------------------------------------------------------------------------------------------------------
# Seeds.

#: Metrics of the printed seeds table: (column, scale, heading).
SEED_TABLE = (("e_max_m", 1e3, "e_max mm"), ("phi_max_deg", 1.0, "Phi_max deg"),
              ("theta_max_deg", 1.0, "Theta_max deg"),
              ("t_smax_s", 1.0, "t_smax s"), ("swing_rms_deg", 1.0, "swing_rms deg"),
              ("t_swing_settle_s", 1.0, "t_swing s"))


def group_columns(spec: SweepSpec) -> tuple:
    """The columns a seeds summary groups by: controller, ``plant`` (if any) and every grid and plant
    column of results.csv but ``seed``."""
    cols = columns(spec)
    return tuple(c for c in cols[:cols.index("load_estimate")] if c not in ("member_id", SEED))


def seeds_summary(rows, spec: SweepSpec):
    """Statistics over the seeds: one row per controller and combination of the other grid columns.

    Args:
      rows: typed results rows (:func:`quadload_jax.sweep.folder.typed_row`, as :func:`run_sweep` returns).

    Returns:
      ``(summary_rows, cols)``: the group columns (:func:`group_columns`; grid values as exact reprs), ``n``
      (seeds), ``fatal_fraction`` (share of seeds with a fatal status bit), then for every metric of
      :data:`~quadload_jax.simulation.metrics.METRIC_NAMES` ``<metric>_mean``, ``_std`` (the sample standard deviation,
      ddof = 1; 0 for one seed), ``_min``, ``_max`` over all seeds, fatal ones included (a non-finite metric
      makes its statistics non-finite).
    """
    keys = group_columns(spec)
    groups = {}
    for r in rows:
        groups.setdefault(tuple(r.get(k) for k in keys), []).append(r)
    out = []
    for key, rs in groups.items():
        row = {k: (repr(float(v)) if isinstance(v, float) else v) for k, v in zip(keys, key)}
        row["n"] = len(rs)
        row["fatal_fraction"] = float(np.mean([bool(r["status"] & plant.STATUS_FATAL) for r in rs]))
        for m in METRIC_NAMES:
            v = np.array([np.nan if r[m] is None else r[m] for r in rs], dtype=np.float64)
            row[f"{m}_mean"] = float(np.mean(v))
            row[f"{m}_std"] = float(np.std(v, ddof=1)) if v.size > 1 else 0.0
            row[f"{m}_min"] = float(np.min(v))
            row[f"{m}_max"] = float(np.max(v))
        out.append(row)
    stats = tuple(f"{m}_{s}" for m in METRIC_NAMES for s in ("mean", "std", "min", "max"))
    cols = keys + ("n", "fatal_fraction") + stats
    return out, cols


def seed_means(rows, spec: SweepSpec) -> list:
    """Rows of the Tables 3 and 4 with a seed axis: per controller and group (:func:`group_columns`), each
    metric's mean over the seeds and the OR of their statuses (a '!' in the tables: some seed was fatal)."""
    keys = group_columns(spec)
    groups = {}
    for r in rows:
        groups.setdefault(tuple(r.get(k) for k in keys), []).append(r)
    out = []
    for rs in groups.values():
        row = dict(rs[0])
        for m in METRIC_NAMES:
            row[m] = float(np.mean([r[m] for r in rs]))
        row["status"] = int(np.bitwise_or.reduce([r["status"] for r in rs]))
        out.append(row)
    return out


def print_seeds_table(summary, spec: SweepSpec, file=None) -> None:
    """The seeds summary as mean +- std of e_max (mm), Phi_max, Theta_max (deg), t_smax (s), swing RMS (deg)
    and t_swing_settle (s), per controller and mass (and the other varied grid columns)."""
    file = file or sys.stdout
    n = len(spec.grid.axis(SEED).values)
    varied = [c for c in group_columns(spec)
              if c not in ("controller", PLANT, LOAD_MASS) and len({r[c] for r in summary}) > 1]
    print(f"\nOver {n} seeds: mean +- std (sample std; fatal: share of seeds with a fatal status)", file=file)
    head = f"  {'ctrl':<9s}{'m_L kg':>8s}" + "".join(f"{c:>16s}" for c in varied)
    head += "".join(f"{h:>19s}" for _, _, h in SEED_TABLE) + f"{'fatal':>7s}"
    print(head, file=file)
    for r in summary:
        line = f"  {r['controller']:<9s}{float(r[LOAD_MASS]):>8.4g}" + "".join(f"{float(r[c]):>16.4g}" for c in varied)
        for k, scale, _ in SEED_TABLE:
            line += f"{format(r[k + '_mean'] * scale, '.4g') + ' +- ' + format(r[k + '_std'] * scale, '.2g'):>19s}"
        print(line + f"{r['fatal_fraction']:>7.2f}", file=file)


def print_sweep_summary(rows, spec: SweepSpec, file=None) -> None:
    """Per controller: members, fatal count, min / median / max of e_max (mm), Phi_max (deg) and t_smax (s)
    over the members with no fatal status."""
    file = file or sys.stdout
    print("\nSummary (min / median / max over members with no fatal status):", file=file)
    for name in spec.controllers:
        rs = [r for r in rows if r["controller"] == name]
        ok = [r for r in rs if not (r["status"] & plant.STATUS_FATAL)]
        parts = [f"  {name}: {len(rs)} members, {len(rs) - len(ok)} fatal"]
        for k, scale, unit in (("e_max_m", 1e3, "mm"), ("phi_max_deg", 1.0, "deg"), ("t_smax_s", 1.0, "s")):
            v = np.array([r[k] for r in ok], dtype=float) * scale
            if v.size:
                parts.append(f"{k} {v.min():.4g} / {np.median(v):.4g} / {v.max():.4g} {unit}")
        print("; ".join(parts), file=file)


def print_report(rows, spec: SweepSpec, file=None) -> None:
    """Tables 3 and 4 beside the paper's (:func:`quadload_jax.paper.print_tables`) for a table grid (with a
    seed axis: of the seed means, :func:`seed_means`), else :func:`print_sweep_summary`; then, with a seed
    axis, :func:`print_seeds_table`."""
    file = file or sys.stdout
    seeds = spec.grid.axis(SEED)
    if is_table_grid(spec):
        if seeds is not None:
            print(f"\nTables 3 and 4 of the mean over {len(seeds.values)} seeds of each metric ('!': some seed "
                  f"has a fatal status; spreads below and in seeds_summary.csv)", file=file)
            print_tables(seed_means(rows, spec), file=file)
        else:
            print_tables(rows, file=file)
    else:
        print_sweep_summary(rows, spec, file=file)
    if seeds is not None:
        print_seeds_table(seeds_summary(rows, spec)[0], spec, file=file)


def figure_member(spec: SweepSpec, controller: str, mass: float = 0.3) -> int:
    """Member id of ``controller`` at the grid mass nearest ``mass``, the other axes at their first value."""
    axes = spec.grid.axes_for(controller)
    idx = [int(np.argmin(np.abs(np.asarray(a.values) - mass))) if a.name == LOAD_MASS else 0 for a in axes]
    return int(np.ravel_multi_index(idx, spec.grid.shape(controller))) if axes else 0


def write_figures(spec: SweepSpec, out_dir: str, mass: float = 0.3) -> list:
    """Figs. 5-11 analogues (:func:`quadload_jax.plots.comparison_figures`) for one member per controller
    (:func:`figure_member`), rerun with its log; returns the paths."""
    from ..plots import comparison_figures  # matplotlib, only when figures are asked for

    logs = {}
    m_fig = None
    for name in spec.controllers:
        i = figure_member(spec, name, mass)
        r = ChunkRunner(spec, name, batch_shape=1, devices=local_devices()[:1], keep_log=True)
        _, _, vals, log = r.run(i, i + 1)
        logs[name] = slice_log(log, 0)
        m_fig = float(vals[LOAD_MASS][0])
    return comparison_figures(logs, out_dir, m_fig)
