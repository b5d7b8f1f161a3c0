"""Figures: the paper's Figs. 5, 7, 8 and 10 for one or several runs (matplotlib, Agg backend)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

_STYLES = ("-", "--", "-.", ":")


def plot_runs(logs: dict, path, title: str = "", fmt: str | None = None) -> None:
    """Write a 4x2 figure to ``path``: x/y tracking (Fig. 5), x/y error (Fig. 7), roll/pitch (Fig. 8) and
    the load's relative position r/s (Fig. 10) to ``path`` (file name or binary file object, ``fmt``
    e.g. "png").  ``logs`` maps a label to a single-run Log (NumPy or JAX)."""
    fig, axes = plt.subplots(4, 2, figsize=(12, 12), sharex=True)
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
    plt.close(fig)
