"""The figure of ``quadload flight --plot``: a window's measured and predicted load path."""

from __future__ import annotations

import numpy as np

from .evaluate import null_prediction


def pick_window(windows, metrics, length_index: int) -> int:
    """The window whose RMS error at ``length_index`` is the median of those that fit it."""
    rms = metrics["rms_m"][:, length_index]
    ok = np.where(np.isfinite(rms))[0]
    return int(ok[np.argsort(rms[ok])[len(ok) // 2]])


def plot_window(fh, windows, predicted, metrics, length_index: int, title: str, fmt: str = "png") -> int:
    """Draw the median window of ``length_index`` to the binary file ``fh``: the load's offset from the
    vehicle's origin (x, y, z against time) measured, predicted and the null model's; returns its index."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w = pick_window(windows, metrics, length_index)
    n = windows.ticks[length_index]
    t = (windows.start_tick[w] + np.arange(1, n + 1)) / windows.rate
    veh = windows.vehicle[w, 1:n + 1]
    null = null_prediction(windows)[w, :n]
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 6.0), sharex=True)
    for j, ax in enumerate(axes):
        ax.plot(t, windows.measured[w, :n, j] - veh[:, j], "k", lw=1.4, label="measured")
        ax.plot(t, predicted[w, :n, j] - veh[:, j], "C3", lw=1.1, label="predicted")
        ax.plot(t, null[:, j] - veh[:, j], "C0--", lw=0.9, label="null model")
        ax.set_ylabel(f"load {'xyz'[j]} - vehicle {'xyz'[j]}, m")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel(f"{windows.names[windows.flight[w]]}, record time, s")
    axes[0].set_title(f"{title}: RMS {metrics['rms_m'][w, length_index]:.3f} m, "
                      f"max {metrics['max_m'][w, length_index]:.3f} m", fontsize=9)
    fig.tight_layout()
    fig.savefig(fh, format=fmt, dpi=80)
    plt.close(fig)
    return w
