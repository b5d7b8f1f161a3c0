"""Figures of the critical-mass study: the simulated surfaces (filled contours, the analytic m_cm as
lines), m_cm against the thrust limit, the Fig. 12 runs, and the recovery after an in-flight load change.

Matplotlib's object-oriented ``Figure`` (no pyplot, imported when a figure is drawn), so a notebook's backend
is left alone; every figure is written by :func:`quadload_jax.plots.save_figure`.
"""

from __future__ import annotations

import math

import numpy as np

from ..plots import new_figure as _figure, save_figure


def _colors() -> list:
    import matplotlib

    return matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]


def _colormap(name: str):
    import matplotlib

    return matplotlib.colormaps[name]


def plot_surfaces(surfaces, path) -> str:
    """PNG: one column per controller, rows = criterion (altitude held / horizontal only); the simulated
    m_cm filled (contour, or cells where the grid is too small for contours), the analytic m_cm as
    labelled contour lines."""
    n = len(surfaces)
    slack = any(s.slack_share is not None for s in surfaces)
    fig = _figure(figsize=(4.6 * n + 1.2, 12.3 if slack else 8.2))
    axes = fig.subplots(3 if slack else 2, n, squeeze=False)
    vmax = max(max(float(np.nanmax(np.concatenate([s.m_cm.ravel(), s.m_cm_xy.ravel(), s.hover]))) for s in surfaces),
               0.1)
    step = 0.1 if vmax > 0.6 else 0.05
    levels = np.arange(0.0, vmax + step, step)
    for c, s in enumerate(surfaces):
        for r, (field, label) in enumerate(((s.m_cm, "mission met, altitude held"),
                                            (s.m_cm_xy, "horizontal criterion only"))):
            ax = axes[r, c]
            x, y = s.thrusts, s.accels
            if x.size >= 2 and y.size >= 2:
                cf = ax.contourf(x, y, field.T, levels=levels, cmap="viridis", extend="max")
                cs = ax.contour(x, y, np.nan_to_num(s.analytic.T, nan=-1.0), levels=levels[1:], colors="w",
                                linewidths=1.0, linestyles="--")
                ax.clabel(cs, fmt="%.2f", fontsize=7, inline_spacing=2)
            else:
                cf = ax.pcolormesh(*_edges(x, y), field.T, cmap="viridis", vmin=0, vmax=vmax, shading="flat")
                for i, xv in enumerate(x):
                    for j, yv in enumerate(y):
                        ax.text(xv, yv, f"sim {field[i, j]:.3f}\nanalytic {s.analytic[i, j]:.3f}",
                                ha="center", va="center", color="w", fontsize=7)
            ax.plot([], [], "w--", label="analytic m_cm (kg)")
            ax.set_xlabel("total thrust limit U1_max (N)")
            ax.set_ylabel("peak mission acceleration a (m/s$^2$)")
            ax.set_title(f"{s.controller}: simulated m_cm (kg)\n{label}", fontsize=10)
            leg = ax.legend(loc="upper left", fontsize=7, facecolor="0.3", framealpha=0.6)
            for t in leg.get_texts():
                t.set_color("w")
            fig.colorbar(cf, ax=ax, label="simulated m_cm (kg)")
        if slack and s.slack_share is not None:
            _plot_slack(fig, axes[2, c], s)
    return save_figure(fig, path)


def _plot_slack(fig, ax, s) -> None:
    """The slack region of one surface: the share of the probed masses whose cable went slack, per cell,
    with the simulated m_cm (altitude held) as black lines."""
    x, y = s.thrusts, s.accels
    pm = ax.pcolormesh(*_edges(x, y), s.slack_share.T, cmap="magma", vmin=0.0, vmax=1.0, shading="flat")
    if x.size >= 2 and y.size >= 2 and np.nanmax(s.m_cm) > 0:
        cs = ax.contour(x, y, s.m_cm.T, levels=6, colors="k", linewidths=0.8)
        ax.clabel(cs, fmt="%.2f", fontsize=7, inline_spacing=2)
    ax.set_xlabel("total thrust limit U1_max (N)")
    ax.set_ylabel("peak mission acceleration a (m/s$^2$)")
    ax.set_title(f"{s.controller}: share of probed masses whose cable went slack\n(lines: simulated m_cm, kg)",
                 fontsize=10)
    fig.colorbar(pm, ax=ax, label="slack share")


def _edges(x, y):
    def e(v):
        if v.size == 1:
            d = 0.5 * max(abs(v[0]) * 0.05, 1e-3)
            return np.array([v[0] - d, v[0] + d])
        mid = 0.5 * (v[1:] + v[:-1])
        return np.concatenate([[2 * v[0] - mid[0]], mid, [2 * v[-1] - mid[-1]]])

    return np.meshgrid(e(x), e(y), indexing="xy")


def plot_surface_lines(surfaces, path) -> str:
    """PNG: m_cm against the thrust limit, one panel per controller, one colour per acceleration; solid:
    simulated (altitude held), dotted: simulated (horizontal only), dashed: analytic; grey: hover limit."""
    n = len(surfaces)
    fig = _figure(figsize=(5.0 * n, 4.4))
    axes = fig.subplots(1, n, squeeze=False)
    for c, s in enumerate(surfaces):
        ax = axes[0, c]
        cmap = _colormap("plasma")
        for j, a in enumerate(s.accels):
            col = cmap(j / max(len(s.accels) - 1, 1) * 0.85)
            ax.plot(s.thrusts, s.m_cm[:, j], "-o", color=col, ms=3, label=f"sim, a = {a:g} m/s$^2$")
            ax.plot(s.thrusts, s.m_cm_xy[:, j], ":", color=col, lw=1)
            ax.plot(s.thrusts, s.analytic[:, j], "--", color=col, lw=1)
        ax.plot(s.thrusts, s.hover, color="0.5", lw=3, alpha=0.4, label="hover limit U1_max/g - m_q")
        ax.plot([], [], "k--", lw=1, label="analytic m_cm")
        ax.plot([], [], "k:", lw=1, label="sim, horizontal only")
        ax.set_xlabel("total thrust limit U1_max (N)")
        ax.set_ylabel("critical motion mass m_cm (kg)")
        ax.set_title(f"{s.controller} ({s.method}, {s.n_runs} runs)")
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    return save_figure(fig, path)


def plot_fig12(rows, logs, path) -> str:
    """PNG: one column per controller; top: x (m) against time with the reference (Fig. 12), bottom:
    altitude error z_ref - z (m); one line per (thrust limit, load mass)."""
    names = list(dict.fromkeys(r["controller"] for r in rows))
    fig = _figure(figsize=(5.2 * len(names), 7.5))
    axes = fig.subplots(2, len(names), squeeze=False, sharex=True)
    styles = ("-.", "--", "-", ":")
    for c, name in enumerate(names):
        sel = [r for r in rows if r["controller"] == name]
        first = logs[(name, sel[0]["u1_max_N"], sel[0]["load_mass_kg"])]
        axes[0, c].plot(first.t, np.asarray(first.ref_pos)[:, 0], "r:", lw=2, label="desired x")
        for i, r in enumerate(sel):
            log = logs[(name, r["u1_max_N"], r["load_mass_kg"])]
            lab = f"m_L = {r['load_mass_kg']:g} kg, U1_max = {r['u1_max_N']:.3f} N"
            axes[0, c].plot(log.t, np.asarray(log.quad_pos)[:, 0], styles[i % 4], lw=1.2, label=lab)
            z_err = np.asarray(log.ref_pos)[:, 2] - np.asarray(log.quad_pos)[:, 2]
            axes[1, c].plot(log.t, z_err, styles[i % 4], lw=1.2, label=lab)
        a = sel[0]["accel_mps2"]
        axes[0, c].set_title(f"Fig. 12, {name}: stage 1, {float(first.ref_pos[-1, 0]):g} m along x in 15 s "
                             f"(a = {a:g} m/s$^2$)", fontsize=9)
        axes[0, c].set_ylabel("x position (m)")
        d = float(first.ref_pos[-1, 0])
        axes[0, c].set_ylim(-0.1 * d, 1.6 * d)
        axes[1, c].set_ylabel("altitude error z_ref - z (m)")
        axes[1, c].set_yscale("symlog", linthresh=0.5)
        axes[1, c].set_ylim(bottom=-0.3)
        axes[1, c].set_xlabel("time (s)")
        for ax in axes[:, c]:
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7)
    return save_figure(fig, path)


def plot_recovery(rows, logs, meta, path, mass: float | None = None, change_time: float | None = None) -> str:
    """PNG, 2 x 2: (a) altitude change z(t) - z(t_c) and (b) horizontal error against time around one
    change (``mass``, ``change_time``: default the heaviest mass and the middle change time), one line per
    controller, the no-change baseline dotted; (c) altitude settling time and (d) peak horizontal error
    after the change, against the change time, one line per controller x mass."""
    names = list(logs)
    masses = sorted(set(meta["mass"].tolist()))
    tcs = sorted(set(t for t in meta["t_change"].tolist() if not math.isnan(t)))
    mass = masses[-1] if mass is None else mass
    change_time = tcs[len(tcs) // 2] if change_time is None else change_time
    i = int(np.nonzero((meta["mass"] == mass) & (meta["t_change"] == change_time))[0][0])
    j = int(np.nonzero((meta["mass"] == mass) & np.isnan(meta["t_change"]))[0][0])
    fig = _figure(figsize=(12, 8))
    axes = fig.subplots(2, 2)
    cols = _colors()
    lo, hi = change_time - 3.0, change_time + 12.0
    kind = rows[0]["kind"] if rows else "drop"
    for c, name in enumerate(names):
        lg = logs[name]
        t = lg.t[i]
        m = (t >= lo) & (t <= hi)
        i_c = int(np.argmin(np.abs(t - change_time)))
        for k, (idx, ls, lab) in enumerate(((i, "-", f"{name}, {kind} at {change_time:g} s"),
                                            (j, ":", f"{name}, no change"))):
            dz = lg.quad_pos[idx][:, 2] - lg.quad_pos[idx][i_c, 2]
            exy = np.hypot(*(lg.ref_pos[idx][:, :2] - lg.quad_pos[idx][:, :2]).T)
            axes[0, 0].plot(t[m], dz[m], ls, color=cols[c % len(cols)], lw=1.2, label=lab)
            axes[0, 1].plot(t[m], exy[m] * 1e3, ls, color=cols[c % len(cols)], lw=1.2, label=lab)
    for ax in axes[0]:
        ax.axvline(change_time, color="k", lw=0.8, alpha=0.5)
        ax.set_xlabel("time (s)")
    axes[0, 0].set_ylabel("altitude change since the change, z - z(t_c) (m)")
    axes[0, 0].set_title(f"{kind} of a {mass:g} kg load (controllers not told)", fontsize=10)
    axes[0, 1].set_ylabel("horizontal error (mm)")
    styles = ("-o", "--s", ":^", "-.v")
    for c, name in enumerate(names):
        for k, mm in enumerate(masses):
            sel = [r for r in rows if r["controller"] == name and r["load_mass_kg"] == mm]
            x = [r["change_time_s"] for r in sel]
            axes[1, 0].plot(x, [r["t_settle_z_s"] for r in sel], styles[k % 4], color=cols[c % len(cols)], ms=4,
                            lw=1, label=f"{name}, {mm:g} kg")
            axes[1, 1].plot(x, [r["peak_err_xy_m"] * 1e3 for r in sel], styles[k % 4], color=cols[c % len(cols)],
                            ms=4, lw=1, label=f"{name}, {mm:g} kg")
    axes[1, 0].set_ylabel("altitude settling after the change, +-2 cm (s)")
    axes[1, 1].set_ylabel("peak horizontal error after the change (mm)")
    axes[1, 1].set_yscale("log")
    for ax in axes[1]:
        ax.set_xlabel("time of the change (s)")
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    return save_figure(fig, path)
