"""Text of ``quadload flight``: the window tables of a judged flight and the summary of a fit."""

from __future__ import annotations

import numpy as np

from .evaluate import SUMMARY_FIELDS
from .phases import PHASES
from .rollout import PARAM_NAMES


def _cell(v) -> str:
    if v is None:
        return "-"
    return f"{v:d}" if isinstance(v, int) else f"{v:.3f}"


def table(title: str, rows: dict) -> list:
    """Lines of one table: a row per window length (``rows``: length -> summary fields)."""
    head = f"  {'window_s':>8}  " + "  ".join(f"{f:>13}" for f in SUMMARY_FIELDS)
    lines = [title, head]
    for length, fields in rows.items():
        lines.append(f"  {length:>8}  " + "  ".join(f"{_cell(fields[f]):>13}" for f in SUMMARY_FIELDS))
    return lines


def judged_text(result: dict) -> str:
    """The report of :func:`~quadload_jax.flight.study.judge`."""
    lines = [f"flight {', '.join(result['flights'])}: {result['model']} model "
             f"(smallest cable tension {result['smallest_tension_n']:.2f} N; {result['seconds']:.1f} s)"]
    lines += table(f"{result['model']}:", result["windows"])
    for name, summary in result["baselines"].items():
        lines += table(f"{name} baseline:", summary["windows"])
    for phase in PHASES:
        lines += table(f"{result['model']}, windows mostly in phase {phase}:", result["by_phase"][phase])
    return "\n".join(lines)


def fit_text(doc: dict, path: str) -> str:
    """The summary of a fit (:func:`~quadload_jax.flight.study.identify`) written to ``path``."""
    fp = doc["fp"]
    lines = [f"fitted on {', '.join(doc['flights'])}: loss {doc['loss_m2']:.5f} m^2 over {doc['fit']['windows']} "
             f"windows of {doc['fit']['fit_length_s']:g} s ({doc['fit']['seconds']:.1f} s of Adam, "
             f"{doc['seconds']:.1f} s in all); written to {path}"]
    for name in PARAM_NAMES:
        value = np.asarray(getattr(fp, name), float)
        spread = doc["spread"][name]["std"]
        lines.append(f"  {name:>15} = {np.array2string(value, precision=4)}   (std across flights "
                     f"{np.array2string(np.asarray(spread), precision=4)})")
    lines.append("  time scales: " + ", ".join(f"{f} {s:.4f}" for f, s in zip(doc["flights"], doc["time_scales"])))
    if "check" in doc:
        c = doc["check"]
        lines.append(f"  check ({c['method']}): loss {c['loss_m2']:.5f} m^2, {c['evaluations']} evaluations, "
                     f"{c['seconds']:.1f} s")
    return "\n".join(lines)
