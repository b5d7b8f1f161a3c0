"""Figures: the paper's Figs. 5-11 for one or several runs.

Uses matplotlib's object-oriented ``Figure`` (no pyplot), imported when the first figure is drawn, so
importing this module costs nothing, leaves the caller's backend alone (a notebook keeps inline plotting)
and works headless.  :func:`save_figure` writes every figure of the project.
"""

from __future__ import annotations

import os

import numpy as np

from .io import atomic_write

_STYLES = ("-", "--", "-.", ":")


def plot_runs(logs: dict, path, title: str = "", fmt: str | None = None) -> None:
    """Write a 4x2 figure to ``path``: x/y tracking (Fig. 5), x/y error (Fig. 7), roll/pitch (Fig. 8) and
    the load's relative position r/s (Fig. 10) to ``path`` (file name or binary file object, ``fmt``
    e.g. "png").  ``logs`` maps a label to a single-run Log (NumPy or JAX)."""
    fig = new_figure(figsize=(12, 12))
    axes = fig.subplots(4, 2, sharex=True)
    first = next(iter(logs.values()))
    t0 = np.asarray(first.t)
    for col, (axis, name) in enumerate(((0, "x"), (1, "y"))):
        axes[0, col].plot(t0, np.asarray(first.ref_pos)[:, axis], "k:", lw=1.5, label="reference")
    for i, (label, log) in enumerate(logs.items()):
        ls = _STYLES[i % len(_STYLES)]
        t = np.asarray(log.t)
        pos = np.asarray(log.quad_pos)
        err = np.asarray(log.ref_pos) - pos
        eul = np.degrees(np.asarray(log.euler))
        cab = np.asarray(log.cable)
        for col in (0, 1):
            axes[0, col].plot(t, pos[:, col], ls, lw=1, label=label)
            axes[1, col].plot(t, err[:, col] * 1e3, ls, lw=1, label=label)
            axes[2, col].plot(t, eul[:, col], ls, lw=1, label=label)
            axes[3, col].plot(t, cab[:, col] * 1e3, ls, lw=1, label=label)
    labels = (
        ("Fig. 5: quadrotor x position (m)", "Fig. 5: quadrotor y position (m)"),
        ("Fig. 7: x error x_ref - x (mm)", "Fig. 7: y error y_ref - y (mm)"),
        ("Fig. 8: roll phi (deg)", "Fig. 8: pitch theta (deg)"),
        ("Fig. 10: relative load position r (mm)", "Fig. 10: relative load position s (mm)"),
    )
    for row in range(4):
        for col in range(2):
            ax = axes[row, col]
            ax.set_ylabel(labels[row][col])
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=8, loc="best")
    for col in (0, 1):
        axes[3, col].set_xlabel("time (s)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format=fmt)


def plot_scenario(logs: dict, path, title: str = "", fmt: str | None = None) -> None:
    """A 3x1 figure of a scenario run (pickup, set-down, release) to ``path``: heights of the vehicle, its
    reference and the load (the ground at z = 0), the cable tension, the cable's angle off the downward
    vertical.  ``logs`` maps a label to a single-run Log."""
    fig = new_figure(figsize=(10, 9))
    axes = fig.subplots(3, 1, sharex=True)
    for i, (label, log) in enumerate(logs.items()):
        ls = _STYLES[i % len(_STYLES)]
        t = np.asarray(log.t)
        q, lp = np.asarray(log.quad_pos), np.asarray(log.load_pos)
        if i == 0:
            axes[0].plot(t, np.asarray(log.ref_pos)[:, 2], "k:", lw=1.5, label="vehicle reference")
            axes[0].axhline(0.0, color="0.4", lw=2.0)
        axes[0].plot(t, q[:, 2], ls, color="C0", label=f"vehicle ({label})")
        axes[0].plot(t, lp[:, 2], ls, color="C3", label=f"load ({label})")
        axes[1].plot(t, np.asarray(log.cable_tension), ls, label=label)
        d = lp - q
        axes[2].plot(t, np.degrees(np.arctan2(np.hypot(d[:, 0], d[:, 1]), -d[:, 2])), ls, label=label)
    axes[0].set_ylabel("height z (m)")
    axes[1].set_ylabel("cable tension (N)")
    axes[2].set_ylabel("cable angle (deg)")
    axes[2].set_xlabel("t (s)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format=fmt)


def new_figure(**kw):
    """A matplotlib ``Figure`` (object-oriented, no pyplot); matplotlib is imported on the first figure."""
    from matplotlib.figure import Figure

    return Figure(**kw)


def save_figure(fig, path, dpi: int = 110) -> str:
    """Lay out ``fig`` and write it to ``path`` atomically, in the format its suffix names (PNG without
    one); returns the absolute path."""
    fig.tight_layout()
    fmt = os.path.splitext(os.fspath(path))[1][1:].lower() or "png"
    return atomic_write(path, lambda fh: fig.savefig(fh, dpi=dpi, format=fmt))


def comparison_figures(logs: dict, out_dir: str, load_mass: float) -> list:
    """Analogues of the paper's Figs. 5-11 for several controllers at one load mass; returns the paths."""
    first = next(iter(logs.values()))
    tag = f"m_L = {load_mass:g} kg"
    return [
        _two_panel(logs, out_dir, tag, "fig05_position.png", "Fig. 5: position", ("x (m)", "y (m)"),
                   lambda L: np.asarray(L.quad_pos), ref=np.asarray(first.ref_pos)),
        _acceleration_figure(logs, out_dir, tag),
        _error_figure(logs, out_dir, tag),
        _two_panel(logs, out_dir, tag, "fig08_roll_pitch.png", "Fig. 8: attitude",
                   ("roll phi (deg)", "pitch theta (deg)"), lambda L: np.degrees(np.asarray(L.euler))),
        _trajectory_figure(logs, out_dir, tag),
        _two_panel(logs, out_dir, tag, "fig10_relative_load_position.png", "Fig. 10: relative load position",
                   ("r (mm)", "s (mm)"), lambda L: np.asarray(L.cable), scale=1e3),
        _path_figure(logs, out_dir, tag),
    ]


def _two_panel(logs, out_dir, tag, fname, title, ylabel, series, ref=None, scale=1.0) -> str:
    """Two panels (x/y or a/b) of ``series(log)[:, col] * scale`` over time for every run, with the
    first run's ``ref`` (n, >= 2) if given; written to ``out_dir/fname``, returns the path."""
    t_ref = np.asarray(next(iter(logs.values())).t)
    fig = new_figure(figsize=(12, 4.2))
    axes = fig.subplots(1, 2)
    for col, axname in enumerate(("x", "y") if ref is not None or "position" in title else ("a", "b")):
        ax = axes[col]
        if ref is not None:
            ax.plot(t_ref, ref[:, col] * scale, "k:", lw=1.5, label="reference")
        for i, (label, log) in enumerate(logs.items()):
            ax.plot(np.asarray(log.t), series(log)[:, col] * scale, _STYLES[i % 4], lw=1, label=label)
        ax.set_xlabel("time (s)")
        ax.set_ylabel(ylabel[col])
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{title}, {tag}")
    return save_figure(fig, os.path.join(out_dir, fname))


def _acceleration_figure(logs, out_dir, tag) -> str:
    """Fig. 6: the desired x acceleration against each run's, from the logged velocity (m/s^2)."""
    first = next(iter(logs.values()))
    fig = new_figure(figsize=(8, 4))
    ax = fig.subplots()
    ax.plot(np.asarray(first.t), np.asarray(first.ref_acc)[:, 0], "k:", lw=1.5, label="desired")
    for i, (label, log) in enumerate(logs.items()):
        t = np.asarray(log.t)
        acc = np.gradient(np.asarray(log.quad_vel)[:, 0], t)
        ax.plot(t, acc, _STYLES[i % 4], lw=1, label=label)
    ax.set_xlim(0, 30)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("x acceleration (m/s$^2$)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"Fig. 6: acceleration profile, {tag}")
    return save_figure(fig, os.path.join(out_dir, "fig06_acceleration.png"))


def _error_figure(logs, out_dir, tag) -> str:
    """Fig. 7: x/y position errors (mm), one row per run, and the desired acceleration below."""
    first = next(iter(logs.values()))
    n = len(logs)
    fig = new_figure(figsize=(12, 2.4 * (n + 1)))
    axes = fig.subplots(n + 1, 2, sharex=True)
    axes = np.atleast_2d(axes)
    for i, (label, log) in enumerate(logs.items()):
        err = (np.asarray(log.ref_pos) - np.asarray(log.quad_pos)) * 1e3
        for col, axname in enumerate("xy"):
            axes[i, col].plot(np.asarray(log.t), err[:, col], lw=1)
            axes[i, col].set_ylabel(f"{label}: {axname} error (mm)")
            axes[i, col].grid(True, alpha=0.3)
    for col, axname in enumerate("xy"):
        axes[n, col].plot(np.asarray(first.t), np.asarray(first.ref_acc)[:, col], "k", lw=1)
        axes[n, col].set_ylabel(f"desired {axname} acc (m/s$^2$)")
        axes[n, col].set_xlabel("time (s)")
        axes[n, col].grid(True, alpha=0.3)
    fig.suptitle(f"Fig. 7: position errors, {tag}")
    return save_figure(fig, os.path.join(out_dir, "fig07_position_error.png"))


def _trajectory_figure(logs, out_dir, tag) -> str:
    """Fig. 9: 3-D paths (m) of the first run's vehicle and load against the desired ones."""
    fig = new_figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    label, log = next(iter(logs.items()))
    qp, lp, rp = np.asarray(log.quad_pos), np.asarray(log.load_pos), np.asarray(log.ref_pos)
    ax.plot(rp[:, 0], rp[:, 1], rp[:, 2], "k--", lw=1, label="desired vehicle path")
    ax.plot(rp[:, 0], rp[:, 1], rp[:, 2] - 0.5, "k:", lw=1, label="desired load path (0.5 m below)")
    ax.plot(qp[:, 0], qp[:, 1], qp[:, 2], lw=1, label=f"{label}: vehicle")
    ax.plot(lp[:, 0], lp[:, 1], lp[:, 2], lw=1, label=f"{label}: load")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(fontsize=8)
    ax.set_title(f"Fig. 9: 3-D trajectory, {tag}")
    return save_figure(fig, os.path.join(out_dir, "fig09_trajectory_3d.png"))


def _path_figure(logs, out_dir, tag) -> str:
    """Fig. 11: x-y paths (m) of every run's vehicle and load against the first run's reference."""
    rp = np.asarray(next(iter(logs.values())).ref_pos)
    fig = new_figure(figsize=(12, 5.5))
    axes = fig.subplots(1, 2)
    for col, (what, key) in enumerate((("vehicle", "quad_pos"), ("load", "load_pos"))):
        ax = axes[col]
        ax.plot(rp[:, 0], rp[:, 1], "k--", lw=1, label="desired")
        for i, (label, log) in enumerate(logs.items()):
            pth = np.asarray(getattr(log, key))
            ax.plot(pth[:, 0], pth[:, 1], _STYLES[i % 4], lw=1, label=label)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title(f"Fig. 11: {what} path, {tag}")
    return save_figure(fig, os.path.join(out_dir, "fig11_paths.png"))
