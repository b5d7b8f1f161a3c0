"""What a finished sweep prints and draws: the paper's Tables 3 and 4 when only the load mass varies (a few
masses), else a per-controller summary; the Figs. 5-11 analogues of one member per controller."""

from __future__ import annotations

import sys

import numpy as np

from .. import plant
from ..batch import slice_log
from ..paper import print_tables
from .grid import LOAD_MASS
from .runner import ChunkRunner, local_devices
from .spec import SweepSpec

#: Tables are printed when only the load mass varies and there are at most this many masses.
TABLE_MAX_MASSES = 64


def describe(spec: SweepSpec) -> str:
    """One line: the controllers, the grid's axes and the number of closed loops."""
    n = sum(spec.grid.size(c) for c in spec.controllers)
    shape = " x ".join(f"{len(a.values)} {a.name}" for a in spec.grid.axes)
    return f"sweep: {', '.join(spec.controllers)} over {shape} ({n} closed loops of {spec.duration:g} s)"


def is_table_grid(spec: SweepSpec) -> bool:
    """Only the load mass varies (for every controller) and there are few enough masses for a table."""
    masses = spec.grid.axis(LOAD_MASS).values
    return len(masses) <= TABLE_MAX_MASSES and all(
        set(spec.grid.varied(c)) <= {LOAD_MASS} for c in spec.controllers)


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
    """Tables 3 and 4 beside the paper's (:func:`quadload_jax.paper.print_tables`) for a table grid, else
    :func:`print_sweep_summary`."""
    file = file or sys.stdout
    if is_table_grid(spec):
        print_tables(rows, file=file)
    else:
        print_sweep_summary(rows, spec, file=file)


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
