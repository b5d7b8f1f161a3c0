"""Theta <-> gains: which gain entries the tuner moves and how a bounded log-gain vector scales them.

The coordinates come from the controller registry (:attr:`ControllerEntry.tunable
<quadload_jax.controllers.registry.ControllerEntry>`): each :class:`TunableParameter` multiplies
``gains.<field>[indices]`` by one common factor (by default x and y, roll and pitch tied: the square
mission is symmetric in them; ``--params full`` moves every entry on its own).  The factor is ``exp(B tanh(theta / B))`` with ``B = log(bound)``: every gain stays
positive and within [base / bound, base * bound], theta = 0 gives the base gains, and the map is smooth.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from ..controllers.registry import REGISTRY, tunable_families


def _tunable(controller: str) -> tuple:
    """The registry's :class:`TunableParameter` entries of ``controller`` (ValueError if it has none)."""
    entry = REGISTRY.get(controller)
    if entry is None or not entry.tunable:
        raise ValueError(f"tuning supports the controllers {', '.join(tunable_families())}, not {controller!r}")
    return entry.tunable


def parameter_names(controller: str) -> tuple:
    """Names of all tunable parameters of ``controller``, in the registry's order (the tied coordinates
    and the single entries that are their alternatives: ``kp_xy`` and ``kp_x``, ``kp_y``)."""
    return tuple(p.name for p in _tunable(controller))


def coordinate_names(controller: str) -> tuple:
    """The tunable parameters without the single-entry alternatives: every gain the tuner can move, once."""
    return tuple(p.name for p in _tunable(controller) if not p.single)


def param_sets(controller: str) -> dict:
    """Named parameter sets of ``controller`` (the registry's ``param_sets``, e.g. ``'full'``: every gain
    entry on its own, PD's 12 position and attitude P and D gains)."""
    return dict(REGISTRY[controller].param_sets)


def expand_params(controller: str, names) -> tuple:
    """``names`` with every set name (:func:`param_sets`) replaced by its members, order kept."""
    sets = param_sets(controller)
    out = []
    for n in names:
        out.extend(sets.get(n, (n,)))
    return tuple(out)


def overlapping(controller: str, names) -> list:
    """Pairs of ``names`` that scale one gain entry twice (e.g. ``kp_xy`` and ``kp_x``)."""
    table = {p.name: p for p in _tunable(controller)}
    owner = {}
    clashes = []
    for n in names:
        if n not in table:
            continue
        for i in table[n].indices:
            key = (table[n].field, i)
            if key in owner and owner[key] != n:
                clashes.append((owner[key], n))
            owner[key] = n
    return sorted(set(clashes))


def default_params(controller: str, objectives) -> tuple:
    """The parameters tuned when the caller does not choose: the registry's ``default`` ones, the altitude
    loop's only when an objective measures the altitude ('e_z', 'e_rms').

    * The altitude pair (PD kp_z, kd_z; SMC lam_z) hardly moves the horizontal objectives (gradient ~1/20 of
      the others'), but Adam's per-coordinate normalisation moves weakly determined coordinates as fast as
      the others and they drift, costing thrust headroom near the lift limit (``docs/autotuning.md``).
    * SMC's switching gains k are not tuned by default: the gradient comes from the boundary-layer law
      'sat', where k acts only as k / Phi inside the layer, and what it learns does not transfer to the
      chattering 'sign' law, whose amplitude is proportional to k; the surface slopes lam transfer.
    """
    with_altitude = bool({"e_z", "e_rms"} & set(objectives))
    return tuple(p.name for p in _tunable(controller) if p.default and (with_altitude or not p.altitude))


def gains_from_theta(controller: str, base_gains, theta, bound: float = 10.0, names=None):
    """Gains with the tuned entries ``base * exp(B tanh(theta / B))``, ``B = log(bound)`` (differentiable).

    ``names``: the parameters theta holds, in order (default: :func:`coordinate_names`).
    """
    table = {p.name: p for p in _tunable(controller)}
    names = coordinate_names(controller) if names is None else tuple(names)
    unknown = [n for n in names if n not in table]
    if unknown:
        raise ValueError(f"unknown {controller} parameter(s) {', '.join(unknown)}; choose from {', '.join(table)}")
    if jnp.shape(theta) != (len(names),):
        raise ValueError(f"theta must have shape ({len(names)},) for parameters {names}, got {jnp.shape(theta)}")
    b = math.log(bound)
    scale = b * jnp.tanh(theta / b)
    fields = base_gains._asdict()
    logm = {}
    for j, name in enumerate(names):
        p = table[name]
        cur = logm.get(p.field, jnp.zeros(jnp.shape(fields[p.field]), theta.dtype))
        logm[p.field] = cur.at[jnp.asarray(p.indices)].add(scale[j])
    for field, lm in logm.items():
        fields[field] = fields[field] * jnp.exp(lm).astype(fields[field].dtype)
    return type(base_gains)(**fields)


def multipliers(controller: str, theta, bound: float = 10.0, names=None) -> dict:
    """Parameter name -> gain / base gain (floats) for ``theta`` (``names`` as in :func:`gains_from_theta`)."""
    b = math.log(bound)
    th = np.asarray(theta, dtype=float)
    names = coordinate_names(controller) if names is None else tuple(names)
    return {n: float(np.exp(b * np.tanh(th[j] / b))) for j, n in enumerate(names)}


def gains_from_multipliers(controller: str, base_gains, mults: dict):
    """Gains with each tuned parameter's entries ``base * mults[name]`` (the ``x_<name>`` columns of a
    tuning history row, or :func:`multipliers`): any iterate of a run, rebuilt from its history."""
    table = {p.name: p for p in _tunable(controller)}
    fields = base_gains._asdict()
    for name, x in mults.items():
        p = table[name]
        fields[p.field] = jnp.asarray(fields[p.field]).at[jnp.asarray(p.indices)].multiply(float(x))
    return type(base_gains)(**fields)
