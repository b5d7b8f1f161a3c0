"""Simulated critical-mass surfaces: for one controller, the largest load mass with which the closed loop
still meets the scaled one-edge mission (:class:`~quadload_jax.critical_mass.evaluate.Criterion`), on a
grid of total thrust limits U1_max (N) and peak accelerations a (m/s^2), beside the paper's formula.

All cells and trial masses of one search step run in one batched call
(:func:`~quadload_jax.critical_mass.evaluate.evaluate_cells`): a dense mass grid (``method='grid'``, one
call), or a geometric probe followed by a vectorised bisection (``method='bisect'``: one call for the probe,
then one per halving, every cell and both criteria in each).
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np

from ..model.params import Params, make_params
from ..presets import PlantPreset
from .analytic import critical_motion_mass, critical_vertical_mass, hover_limit
from .evaluate import Criterion, evaluate_cells, mission_config, plant_inputs, surface_config, surface_mission


class Surface(NamedTuple):
    """A simulated critical-mass surface of one controller (arrays NumPy, kg unless stated).

    Attributes:
      controller: name.  thrusts: (T,) total thrust limits U1_max, N.  accels: (A,) peak accelerations, m/s^2.
      m_cm: (T, A) largest load mass found to meet the mission with the default criterion (the commanded
        acceleration achieved with the thrust off its limit, the altitude held;
        :class:`~quadload_jax.critical_mass.criterion.Criterion`); 0 where even ``m_range[0]`` fails.  m_cm_upper: (T, A) the lightest mass found to fail above it
        (the true value lies in [m_cm, m_cm_upper]); nan where nothing in ``m_range`` failed (censored).
      m_cm_xy, m_cm_xy_upper: the same for the path-only criterion (``pass_xy``: status, acceleration,
        tracking and arrival; horizontal on the x edge, 3-D for a climb or descent).
      analytic: (T, A) :func:`critical_motion_mass`.  hover: (T,) :func:`hover_limit`.
      method: 'grid' or 'bisect'.  m_range: (m_min, m_max) searched.  n_runs: closed loops run.
      wall_s: wall time including compilation, s.  criterion: the :class:`Criterion`.
      m_cm_unlimited, m_cm_unlimited_upper: (A,) the same search without a thrust limit (rotor speed
        unbounded; nan if not computed): what the controller's own robustness allows, the ceiling the
        thrust-limited surface cannot exceed.
      slack_share: (T, A) share of the first call's masses per cell (the probe, or the grid) with which the
        cable went slack at some time (status bit 1 or 256; fatal for the rigid cable, informational for
        the hybrid and elastic ones; a load too heavy to hold falls with the vehicle and counts too).
        slack_mass: (T, A) the heaviest of them up to the cell's m_cm (the loads the mission is met with)
        whose cable went slack, kg (0: none): the light-load slack region is the masses below it.
      slack_share_unlimited, slack_mass_unlimited: (A,) the same without a thrust limit (nan if not computed).
      direction: of the one-edge mission (``'x'``, ``'down'``, ``'up'``;
        :data:`~quadload_jax.critical_mass.evaluate.DIRECTIONS`); for a library mission how it is judged:
        ``'xy'`` (horizontal, altitude held) or ``'3d'`` (its altitude reference moves).
      mission: the library mission's spec (None: the one edge).  mission_scale: (A,) the factor each
        acceleration scales it by (a / its peak reference acceleration; None: the one edge).
      stability, stability_unlimited: (T, A) and (A,) ``'stable'`` / ``'unstable'`` / ``'n/a'``: whether each
        cell's limit is a loss of the hover loop's stability (:mod:`quadload_jax.stability.limits`; None:
        not computed).  stability_mass: the lightest load whose hover loop is unstable, kg (nan: none or not
        computed).
    """

    controller: str
    thrusts: np.ndarray
    accels: np.ndarray
    m_cm: np.ndarray
    m_cm_upper: np.ndarray
    m_cm_xy: np.ndarray
    m_cm_xy_upper: np.ndarray
    analytic: np.ndarray
    hover: np.ndarray
    method: str
    m_range: tuple
    n_runs: int
    wall_s: float
    criterion: Criterion
    m_cm_unlimited: np.ndarray
    m_cm_unlimited_upper: np.ndarray
    slack_share: np.ndarray | None = None
    slack_mass: np.ndarray | None = None
    slack_share_unlimited: np.ndarray | None = None
    slack_mass_unlimited: np.ndarray | None = None
    direction: str = "x"
    mission: str | None = None
    mission_scale: np.ndarray | None = None
    stability: np.ndarray | None = None
    stability_unlimited: np.ndarray | None = None
    stability_mass: float = math.nan


def _grid_result(passed, masses):
    """(m_cm, upper) from pass flags (..., n) on an ascending mass grid: the largest mass below the first
    failure (0 if the lightest fails; the heaviest, upper nan, if none fails)."""
    n = masses.shape[0]
    fail = ~passed
    first_fail = np.where(fail.any(-1), np.argmax(fail, -1), n)
    m_cm = np.where(first_fail > 0, masses[np.maximum(first_fail - 1, 0)], 0.0)
    upper = np.where(first_fail < n, masses[np.minimum(first_fail, n - 1)], np.nan)
    return m_cm, upper


def _grid_search(run, tt, aa, m_min, m_max, n_mass, name, verbose):
    """m_cm and upper brackets, both criteria, from ``n_mass`` masses evenly over [m_min, m_max] per cell
    in one call; returns (m_cm, m_up, m_xy, m_xy_up, n_runs)."""
    if n_mass < 2:
        raise ValueError("n_mass must be >= 2")
    T, A = tt.shape
    masses = np.linspace(m_min, m_max, int(n_mass))
    out = run(np.repeat(tt.ravel(), masses.size), np.repeat(aa.ravel(), masses.size), np.tile(masses, T * A))
    p_full = out["pass"].reshape(T, A, -1)
    p_xy = out["pass_xy"].reshape(T, A, -1)
    m_cm, m_up = _grid_result(p_full, masses)
    m_xy, m_xy_up = _grid_result(p_xy, masses)
    for label, p in (("altitude held", p_full), ("horizontal", p_xy)):
        nonmono = np.any(~p[..., :-1] & p[..., 1:])  # a pass above a failure
        if nonmono and verbose:
            print(f"[{name}] note: pass/fail not monotone in the mass somewhere ({label})")
    return m_cm, m_up, m_xy, m_xy_up, T * A * masses.size


def _bisect_search(run, tt, aa, m_min, m_max, n_probe, iters, name, verbose):
    """m_cm and upper brackets, both criteria: a geometric probe of ``n_probe`` masses per cell (one call),
    then ``iters`` halvings between the largest passing probe and the next one, every cell and both
    criteria in one call per halving (criterion-0 slots first); returns (m_cm, m_up, m_xy, m_xy_up, n_runs)."""
    if iters < 0 or n_probe < 2:
        raise ValueError("need iters >= 0 and n_probe >= 2")
    T, A = tt.shape
    probes = np.geomspace(m_min, m_max, int(n_probe))
    out = run(np.repeat(tt.ravel(), probes.size), np.repeat(aa.ravel(), probes.size), np.tile(probes, T * A))
    n_runs = T * A * probes.size
    passed = np.stack([out["pass"].reshape(T * A, -1), out["pass_xy"].reshape(T * A, -1)])  # (2, TA, P)
    any_pass = passed.any(-1)
    k = np.where(any_pass, probes.size - 1 - np.argmax(passed[..., ::-1], -1), 0)  # largest passing probe
    censored = any_pass & (k == probes.size - 1)
    lo = probes[k]
    hi = probes[np.minimum(k + 1, probes.size - 1)]
    th = np.concatenate([tt.ravel(), tt.ravel()])
    ac = np.concatenate([aa.ravel(), aa.ravel()])
    for _ in range(int(iters)):
        mid = 0.5 * (lo + hi)
        out = run(th, ac, mid.ravel())
        n_runs += th.size
        ok = np.stack([out["pass"][: T * A], out["pass_xy"][T * A:]])
        lo = np.where(ok, mid, lo)
        hi = np.where(ok, hi, mid)
    res = np.where(any_pass, lo, 0.0)
    up = np.where(any_pass, np.where(censored, np.nan, hi), m_min)
    if verbose:
        for c, label in enumerate(("altitude held", "horizontal")):
            p = passed[c]
            if np.any(~p[:, :-1] & p[:, 1:]):
                print(f"[{name}] note: a probe passes above a failing one ({label}): m_cm is the "
                      f"largest passing mass", flush=True)
    return res[0].reshape(T, A), up[0].reshape(T, A), res[1].reshape(T, A), up[1].reshape(T, A), n_runs


def simulated_surface(controller, gains, thrusts, accels, *, name: str | None = None, method: str = "bisect",
                      m_range=None, n_mass: int = 24, iters: int = 6, n_probe: int = 10, hold_time: float = 10.0,
                      crit: Criterion = Criterion(), dt: float = 1e-3, base_params: Params | None = None,
                      dtype=None, verbose: bool = False, unlimited: bool = True, plant: PlantPreset | None = None,
                      seed: int = 0, settle_time: float = 0.0, direction: str = "x", mission=None) -> Surface:
    """Simulated critical motion mass of ``controller`` on the (thrust limit x acceleration) grid.

    Args:
      thrusts: (T,) total thrust limits U1_max, N.  accels: (A,) peak accelerations of the scaled
        one-edge mission (:func:`~quadload_jax.critical_mass.evaluate.scaled_mission`), m/s^2.
      method: m_cm is the largest mass found to pass (the definition: the heaviest load with which the
        mission is still met; below it a controller may fail at a lighter load, e.g. the 'sign' SMC's limit
        cycle at 0.005 kg, which the grid shows).  ``'grid'``: ``n_mass`` masses evenly over ``m_range``
        for every cell, all T*A*n_mass closed loops in one vmapped call; resolution the grid spacing.
        ``'bisect'``: a coarse probe of ``n_probe`` masses per cell, geometrically spaced over ``m_range``
        (one call), then a vectorised bisection between the largest passing probe and the next one, for
        every cell and both criteria at once (2*T*A closed loops per call, ``iters`` calls, one
        compilation).  Resolution: the probe interval / 2^iters (0.6 kg / 64 = 9 g at the top with the
        defaults); the brackets lie on one grid common to all cells, so the result is exactly monotone
        in the thrust limit wherever pass/fail is monotone in the mass between probes.
      m_range: (m_min, m_max), kg.  Default (0.005, 1.25 x the hover limit of the largest thrust).
      hold_time: hover after the 15 s edge, s.  dt: physics step, s.
      unlimited: also search each acceleration without a thrust limit (one more row of cells, same calls).
      plant: the plant preset (None: the paper's ideal vehicle): its model, parameters (in the default
        ``base_params``) and environment in every cell.  seed: every cell's key is
        ``jax.random.PRNGKey(seed)`` (the same noise sequence in every cell).
      settle_time: hover before the edge, s (the criterion's windows shift with it).
      direction: of the edge: ``'x'`` (the paper's), ``'down'`` or ``'up'`` (judged in 3-D; the analytic
        surface is then :func:`~quadload_jax.critical_mass.analytic.critical_vertical_mass`).
      mission: a library mission (or :class:`~quadload_jax.critical_mass.evaluate.SurfaceMission`) flown
        instead of the edge, scaled to each acceleration (``hold_time``, ``settle_time``, ``direction``
        unused); the analytic surface is then the rigid-body thrust bound U1_max / max_t |k a_ref(t) + g e_z|
        - m_q of each scaled copy (:func:`mission_bound`; the paper's formula for the edge).

    Returns:
      :class:`Surface`.
    """
    thrusts, accels = _checked_grid(thrusts, accels, method)
    model, kw, _, _ = plant_inputs(plant, controller, dt, dtype, seed)
    base = base_params if base_params is not None else make_params(0.1, dtype=dtype, **kw)
    g0, mq = float(base.gravity), float(base.quad_mass)
    m_min, m_max = _mass_range(m_range, thrusts, g0, mq)
    sm = None if mission is None else surface_mission(mission)
    if sm is None:
        cfg = surface_config(hold_time, controller, dt, model=model, settle_time=settle_time)
    else:
        cfg = mission_config(sm.mission, controller, dt, model=model)
    t0 = time.perf_counter()
    n_lim = thrusts.size
    if unlimited:
        thrusts = np.concatenate([thrusts, [np.inf]])
    tt, aa = np.meshgrid(thrusts, accels, indexing="ij")  # (T, A)

    first = {}

    def run(th, ac, ms):
        out = evaluate_cells(controller, gains, th, ac, ms, base_params=base, hold_time=hold_time, config=cfg,
                             crit=crit, dtype=dtype, plant=plant, seed=seed, settle_time=settle_time,
                             direction=direction, mission=sm)
        first.setdefault("slack", (out["slack"], ms))  # the probe (or grid) call: the same masses in every cell
        return out

    if method == "grid":
        found = _grid_search(run, tt, aa, m_min, m_max, n_mass, name, verbose)
    else:
        found = _bisect_search(run, tt, aa, m_min, m_max, n_probe, iters, name, verbose)
    wall = time.perf_counter() - t0
    return _surface(controller, name, method, crit, direction, sm, cfg, thrusts, accels, tt, aa, n_lim, unlimited,
                    found, first["slack"], (m_min, m_max), mq, g0, wall, verbose)


def _checked_grid(thrusts, accels, method):
    """``thrusts`` (N) and ``accels`` (m/s^2) as flat float arrays, ValueError for an empty, non-positive
    or non-finite one or an unknown search ``method``."""
    thrusts = np.asarray(thrusts, float).ravel()
    accels = np.asarray(accels, float).ravel()
    if thrusts.size < 1 or accels.size < 1:
        raise ValueError("need at least one thrust limit and one acceleration")
    if not (np.all(np.isfinite(thrusts)) and np.all(thrusts > 0)):
        raise ValueError(f"thrust limits must be positive and finite (N), got {thrusts.tolist()}")
    if not (np.all(np.isfinite(accels)) and np.all(accels > 0)):
        raise ValueError(f"accelerations must be positive and finite (m/s^2), got {accels.tolist()}")
    if method not in ("grid", "bisect"):
        raise ValueError(f"method must be 'grid' or 'bisect', got {method!r}")
    return thrusts, accels


def _mass_range(m_range, thrusts, g0, mq):
    """(m_min, m_max) searched, kg: ``m_range``, by default (0.005, 1.25 x the hover limit of the largest
    thrust); ValueError unless 0 < m_min < m_max < inf."""
    if m_range is None:
        m_range = (0.005, 1.25 * (float(thrusts.max()) / g0 - mq))
    m_min, m_max = (float(v) for v in m_range)
    if not (0 < m_min < m_max and math.isfinite(m_max)):
        raise ValueError(f"mass range must satisfy 0 < m_min < m_max, got {m_range}")
    return m_min, m_max


def _surface(controller, name, method, crit, direction, sm, cfg, thrusts, accels, tt, aa, n_lim, unlimited,
             found, first_slack, m_range, mq, g0, wall, verbose) -> Surface:
    """The :class:`Surface` of a search: ``found`` = (m_cm, m_up, m_xy, m_xy_up, n_runs) over the (T, A)
    cells ``tt``, ``aa`` of ``thrusts`` (its first ``n_lim`` entries limits, then the unlimited row if
    ``unlimited``) x ``accels``; ``first_slack`` = (slack flags, masses) of the first call, for the slack
    statistics."""
    m_cm, m_up, m_xy, m_xy_up, n_runs = found
    slack, probed = (np.asarray(x).reshape(tt.shape + (-1,)) for x in first_slack)
    share = slack.mean(-1)
    heaviest = np.where(slack & (probed <= m_cm[..., None]), probed, 0.0).max(-1)
    thrusts = thrusts[:n_lim]
    if unlimited:
        unl, unl_up, unl_share, unl_heavy = m_cm[n_lim], m_up[n_lim], share[n_lim], heaviest[n_lim]
    else:
        unl = unl_up = unl_share = unl_heavy = np.full(accels.size, np.nan)
    m_cm, m_up, m_xy, m_xy_up, share, heaviest = (x[:n_lim] for x in (m_cm, m_up, m_xy, m_xy_up, share, heaviest))
    tt, aa = tt[:n_lim], aa[:n_lim]
    if sm is None:
        formula = critical_motion_mass if direction == "x" else critical_vertical_mass
        analytic = np.asarray(formula(tt, aa, mq, g0))
    else:
        analytic = mission_bound(tt, aa, sm.acc / sm.peak_accel, mq, g0)
        direction = "3d" if sm.vertical else "xy"
    hover = np.asarray(hover_limit(thrusts, mq, g0))
    if verbose:
        print(f"[{name}] {n_runs} closed loops x {cfg.duration:g} s ({method}) in {wall:.1f} s", flush=True)
    return Surface(name or getattr(controller, "name", "?"), thrusts, accels, m_cm, m_up, m_xy, m_xy_up,
                   analytic, hover, method, m_range, int(n_runs), wall, crit, unl, unl_up, share, heaviest,
                   unl_share, unl_heavy, direction, None if sm is None else sm.spec,
                   None if sm is None else accels / sm.peak_accel)


def mission_bound(u1_max, accel, unit_acc, quad_mass: float, gravity: float) -> np.ndarray:
    """The rigid-body critical mass of a mission scaled to peak acceleration ``accel`` (m/s^2):
    U1_max / max_t |accel a_1(t) + g e_z| - m_q, kg, where ``unit_acc`` (n, 3) are samples of the mission's
    reference acceleration per m/s^2 of its peak (world, z up): the heaviest load vehicle and load, moving
    as one body along the reference, can carry at its most demanding instant; ``nan`` where negative.  For
    the one horizontal edge it is the paper's m_cm, for a climb or descent the vertical one.  ``u1_max``
    (N) and ``accel`` broadcast (NumPy)."""
    a = np.asarray(accel, float)
    uniq, inverse = np.unique(a, return_inverse=True)
    need = np.array([np.max(np.linalg.norm(k * unit_acc + [0.0, 0.0, gravity], axis=-1)) for k in uniq])
    m = np.asarray(u1_max, float) / need[inverse.reshape(a.shape)] - quad_mass
    return np.where(m >= -1e-12, np.maximum(m, 0.0), np.nan)


SURFACE_COLUMNS = ("controller", "u1_max_N", "accel_mps2", "m_cm_sim_kg", "m_cm_sim_upper_kg", "m_cm_xy_kg",
                   "m_cm_xy_upper_kg", "m_cm_analytic_kg", "hover_limit_kg", "method", "note", "direction",
                   "slack_share", "slack_mass_max_kg", "stability", "stability_mass_kg")
#: Columns added after :data:`SURFACE_COLUMNS` for a library mission: its spec and each row's scale factor.
MISSION_COLUMNS = ("mission", "mission_scale")


def _mission_cells(s, j) -> dict:
    return {} if s.mission is None else {"mission": s.mission, "mission_scale": float(s.mission_scale[j])}


def _slack(s, field, *index):
    x = getattr(s, field)
    return math.nan if x is None else float(x[index])


def _stability(s, field, *index) -> dict:
    x = getattr(s, field)
    return {"stability": "" if x is None else str(x[index]), "stability_mass_kg": float(s.stability_mass)}


def surface_rows(surfaces) -> list:
    """One dict per (controller, thrust, accel) cell (the CSV rows)."""
    rows = []
    for s in surfaces:
        for i, u in enumerate(s.thrusts):
            for j, a in enumerate(s.accels):
                notes = []
                if s.m_cm[i, j] == 0.0:
                    notes.append(f"fails at {s.m_range[0]:g} kg")
                if np.isnan(s.m_cm_upper[i, j]) or np.isnan(s.m_cm_xy_upper[i, j]):
                    notes.append(f"censored at {s.m_range[1]:.3g} kg")
                rows.append({
                    "controller": s.controller, "u1_max_N": float(u), "accel_mps2": float(a),
                    "m_cm_sim_kg": float(s.m_cm[i, j]), "m_cm_sim_upper_kg": float(s.m_cm_upper[i, j]),
                    "m_cm_xy_kg": float(s.m_cm_xy[i, j]), "m_cm_xy_upper_kg": float(s.m_cm_xy_upper[i, j]),
                    "m_cm_analytic_kg": float(s.analytic[i, j]), "hover_limit_kg": float(s.hover[i]),
                    "method": s.method, "note": "; ".join(notes), "direction": s.direction,
                    "slack_share": _slack(s, "slack_share", i, j), "slack_mass_max_kg": _slack(s, "slack_mass", i, j),
                    **_stability(s, "stability", i, j), **_mission_cells(s, j),
                })
        if np.any(np.isfinite(s.m_cm_unlimited)):
            for j, a in enumerate(s.accels):
                rows.append({
                    "controller": s.controller, "u1_max_N": math.inf, "accel_mps2": float(a),
                    "m_cm_sim_kg": float(s.m_cm_unlimited[j]), "m_cm_sim_upper_kg": float(s.m_cm_unlimited_upper[j]),
                    "m_cm_xy_kg": math.nan, "m_cm_xy_upper_kg": math.nan, "m_cm_analytic_kg": math.inf,
                    "hover_limit_kg": math.inf, "method": s.method,
                    "note": "no thrust limit (robustness ceiling)" + (
                        f"; censored at {s.m_range[1]:.3g} kg" if np.isnan(s.m_cm_unlimited_upper[j]) else ""),
                    "direction": s.direction, "slack_share": _slack(s, "slack_share_unlimited", j),
                    "slack_mass_max_kg": _slack(s, "slack_mass_unlimited", j),
                    **_stability(s, "stability_unlimited", j), **_mission_cells(s, j),
                })
    return rows

