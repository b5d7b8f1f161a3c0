"""Critical motion mass (paper Sec. 5): analytic formulas, simulated surfaces, the Fig. 12 experiment, and
loads whose mass changes in flight.  See ``docs/critical_mass.md`` for the definitions and the numbers.

Analytic (vectorised ``jnp``, any broadcastable shapes)::

    m_cm(U1_max, a) = U1_max cos(atan(a/g)) / g - m_q          critical_motion_mass
    a_cm(m_L, U1_max) = sqrt(U1_max^2 - ((m_q + m_L) g)^2) / (m_q + m_L)   critical_acceleration

They are exact inverses of each other: (m_q + m_cm) sqrt(g^2 + a^2) = U1_max.

Simulated: for a controller, the largest load mass for which the closed loop still *meets the mission*
(:class:`Criterion`) on the one-edge mission of Fig. 12 with its profile scaled to a peak acceleration a
(edge length 31.25 a, timing unchanged), as a function of the rotors' total thrust limit U1_max and a.
All cells and trial masses of one controller run in one jitted, vmapped call (mission, load mass and
rotor limit batched); :func:`simulated_surface` does either a dense mass grid (``method='grid'``, one
call) or a geometric probe followed by a vectorised bisection (``method='bisect'``: one call for the
probe, then one per halving, every cell and both criteria in each).

Fig. 12 (:func:`fig12_experiment`) and the in-flight load changes (:func:`drop_sweep`) reuse
:func:`quadload_jax.sweep.run_batch`.
"""

from __future__ import annotations

import csv
import functools
import io
import math
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import plant
from .mission import SQUARE_DIRECTIONS, Mission, square_mission
from .params import GRAVITY, TABLE1, Params, make_params
from .rollout import LoadSchedule, SimConfig, rollout

#: Peak acceleration of the paper's profile (1.0 m edge, 2.5 s + 10 s + 2.5 s), m/s^2.
PAPER_ACCEL = 0.032
#: Edge length per unit peak acceleration with the paper's timing: (accel_time (accel_time + cruise)), s^2.
_EDGE_PER_ACCEL = 2.5 * (2.5 + 10.0)


# ----------------------------------------------------------------------------------------------------------
# Analytic formulas (Sec. 5).


def critical_motion_mass(u1_max, accel, quad_mass=TABLE1["quad_mass"], gravity=GRAVITY):
    """The paper's critical motion mass m_cm = U1_max cos(atan(a/g))/g - m_q, kg (vectorised).

    Args:
      u1_max: maximum total thrust, N.  accel: desired (horizontal) acceleration, m/s^2.

    Returns:
      m_cm, broadcast shape; ``nan`` where it would be negative (not even the bare vehicle can hover and
      accelerate at ``a``) or where an input is not finite.
    """
    u1 = jnp.asarray(u1_max, dtype=jnp.result_type(float))
    a = jnp.asarray(accel, dtype=u1.dtype)
    m = u1 * jnp.cos(jnp.arctan(a / gravity)) / gravity - quad_mass
    tol = 8.0 * jnp.finfo(m.dtype).eps * quad_mass
    return jnp.where(m >= -tol, jnp.maximum(m, 0.0), jnp.nan)


def critical_acceleration(load_mass, u1_max, quad_mass=TABLE1["quad_mass"], gravity=GRAVITY):
    """The paper's critical mass-related acceleration a_cm = sqrt(U1_max^2 - (M g)^2)/M, M = m_q + m_L,
    m/s^2 (vectorised): the largest horizontal acceleration vehicle and load can share while holding
    altitude.  ``nan`` where U1_max < M g (the pair cannot even hover)."""
    m = jnp.asarray(load_mass, dtype=jnp.result_type(float))
    u1 = jnp.asarray(u1_max, dtype=m.dtype)
    big_m = quad_mass + m
    d = u1**2 - (big_m * gravity) ** 2
    tol = 8.0 * jnp.finfo(d.dtype).eps * u1**2  # exactly at the hover limit: 0, not nan from round-off
    return jnp.where(d >= -tol, jnp.sqrt(jnp.maximum(d, 0.0)) / big_m, jnp.nan)


def thrust_for_critical_mass(m_cm, accel, quad_mass=TABLE1["quad_mass"], gravity=GRAVITY):
    """Inverse of :func:`critical_motion_mass` in U1_max: (m_q + m_cm) sqrt(g^2 + a^2), N."""
    m = jnp.asarray(m_cm, dtype=jnp.result_type(float))
    a = jnp.asarray(accel, dtype=m.dtype)
    return (quad_mass + m) * jnp.sqrt(gravity**2 + a**2)


def hover_limit(u1_max, quad_mass=TABLE1["quad_mass"], gravity=GRAVITY):
    """Heaviest load the thrust limit can hold in hover, U1_max/g - m_q, kg (= m_cm at a = 0)."""
    return jnp.asarray(u1_max, dtype=jnp.result_type(float)) / gravity - quad_mass


def scaled_mission(accel, hold_time: float = 10.0, dtype=None) -> Mission:
    """The Fig. 12 one-edge mission (+x, 2.5 s accel, 10 s cruise, 2.5 s brake, then ``hold_time`` s of
    hover) with its profile scaled to peak acceleration ``accel`` m/s^2: edge length 31.25 a m (1.0 m at
    the paper's 0.032 m/s^2), timing unchanged, so arrival windows are the same in every cell."""
    return square_mission(edge_length=float(accel) * _EDGE_PER_ACCEL, accel_time=2.5, cruise_time=10.0,
                          hover_time=hold_time, directions=SQUARE_DIRECTIONS[:1], dtype=dtype)


# ----------------------------------------------------------------------------------------------------------
# "Meets the mission".


class Criterion(NamedTuple):
    """When a closed loop meets the one-edge mission (all tolerances relative to the edge length D, so a
    scaled profile is judged alike in every cell).

    Attributes:
      e_frac, e_abs: horizontal tracking: max_t |p_xy,ref - p_xy| <= max(e_abs, e_frac D) (0.1 m, 0.1:
        10 cm up to a 1 m edge, 10 % of longer edges).
      arrive_frac, arrive_abs: arrival radius max(arrive_abs, arrive_frac D) (0.05 m, 0.02: 5 cm up to a
        2.5 m edge; the SMC's 'sign' limit cycle alone is 1-3 cm).
      arrive_window: arrival no later than this many seconds after the reference arrives (end of the
        edge, 15 s); arrival time = the first time after which the vehicle stays within the arrival radius
        of the destination (horizontal distance) until the end of the run.  (2 s; the paper's 0.55 kg
        case arrives 4 s late and is its example of a failure.)
      z_tol, vz_tol, drift_window: the default criterion (``pass``) also needs the altitude *held*:
        max |z_ref - z| <= z_tol (1.0 m) and |mean vertical speed| over the last ``drift_window`` (2 s)
        <= vz_tol (5 mm/s).  A bounded steady offset (the m_q-only PD's m_L g/(m_q K_pz), 0.49 m per kg)
        passes; sinking (thrust too small to hover, or the Table 2 SMC whose k_z is below the load's
        weight) fails.  The horizontal-only criterion (``pass_xy``) is evaluated from the same runs.
      Any fatal status bit (slack cable, load above the vehicle, non-finite state) fails both.
    """

    e_frac: float = 0.1
    e_abs: float = 0.1
    arrive_frac: float = 0.02
    arrive_abs: float = 0.05
    arrive_window: float = 2.0
    z_tol: float = 1.0
    vz_tol: float = 0.005
    drift_window: float = 2.0


def _run_summary(log, status, mission: Mission, dt_log: float, crit: Criterion):
    """Per-run scalars from a (coarse) log of one run (inside jit/vmap)."""
    t = log.t
    err = log.ref_pos - log.quad_pos
    e_xy = jnp.sqrt(err[:, 0] ** 2 + err[:, 1] ** 2)
    edge = mission.edge_length
    dest = mission.start + edge * mission.directions[-1]  # one edge: the destination
    dist = jnp.sqrt(jnp.sum((log.quad_pos[:, :2] - dest[:2]) ** 2, axis=-1))
    t_end_edge = 2.0 * mission.accel_time + mission.cruise_time
    radius = jnp.maximum(crit.arrive_abs, crit.arrive_frac * edge)
    outside = dist > radius
    # first time after which it stays inside: one sample after the last outside sample
    last_out = jnp.max(jnp.where(outside, t, -jnp.inf))
    arrival = jnp.where(outside[-1], jnp.inf, jnp.where(jnp.any(outside), last_out + dt_log, t[0]))
    first_reach = jnp.min(jnp.where(outside, jnp.inf, t))
    n_drift = max(1, int(round(crit.drift_window / dt_log)))
    vz_mean = jnp.mean(log.quad_vel[-n_drift:, 2])
    e_max_xy = jnp.max(e_xy)
    e_max_z = jnp.max(jnp.abs(err[:, 2]))
    ok_status = (status & plant.STATUS_FATAL) == 0
    e_tol = jnp.maximum(crit.e_abs, crit.e_frac * edge)
    ok_xy = ok_status & (e_max_xy <= e_tol) & (arrival <= t_end_edge + crit.arrive_window)
    ok_z = (e_max_z <= crit.z_tol) & (jnp.abs(vz_mean) <= crit.vz_tol)
    return {
        "e_max_xy_m": e_max_xy,
        "e_max_z_m": e_max_z,
        "vz_end_mps": vz_mean,
        "arrival_s": arrival,
        "first_reach_s": first_reach,
        "pass_xy": ok_xy,
        "pass": ok_xy & ok_z,
        "status": status,
    }


@functools.partial(jax.jit, static_argnames=("controller", "config", "crit"))
def _evaluate_batch(params_b: Params, gains, mission_b: Mission, controller, config: SimConfig, crit: Criterion):
    dt_log = config.dt * config.log_every

    def one(p, m):
        s0 = plant.hover_state(p, m.start)
        res = rollout(p, gains, m, s0, controller, config, keep_log=True)
        return _run_summary(res.log, res.status, m, dt_log, crit)

    return jax.vmap(one)(params_b, mission_b)


def _cells_params(base: Params, thrusts, masses) -> Params:
    """Params batched over (thrust, mass) pairs of equal length."""
    b = base.thrust_coeff
    w = np.sqrt(np.asarray(thrusts, float) / (4.0 * float(b)))
    fields = {}
    n = len(w)
    for name, leaf in base._asdict().items():
        leaf = jnp.asarray(leaf)
        if name == "rotor_speed_max":
            fields[name] = jnp.asarray(w, leaf.dtype)
        elif name == "load_mass":
            fields[name] = jnp.asarray(masses, leaf.dtype)
        else:
            fields[name] = jnp.broadcast_to(leaf, (n,) + leaf.shape)
    return Params(**fields)


def _cells_missions(accels, hold_time, dtype) -> Mission:
    ms = [scaled_mission(a, hold_time, dtype) for a in np.asarray(accels, float)]
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ms)


def evaluate_cells(controller, gains, thrusts, accels, masses, *, base_params: Params | None = None,
                   hold_time: float = 10.0, config: SimConfig | None = None, crit: Criterion = Criterion(),
                   dtype=None) -> dict:
    """Run the one-edge mission for every (thrust N, accel m/s^2, load mass kg) triple (1-D arrays of
    one length B) in one jitted, vmapped call; returns the dict of (B,) NumPy arrays of
    :func:`_run_summary` (``pass`` for the default criterion with altitude, ``pass_xy`` horizontal only)."""
    dtype = dtype or jnp.result_type(float)
    base = base_params if base_params is not None else make_params(0.1, dtype=dtype)
    cfg = config or surface_config(hold_time, controller)
    thrusts, accels, masses = (np.asarray(x, float).ravel() for x in (thrusts, accels, masses))
    if not (thrusts.shape == accels.shape == masses.shape):
        raise ValueError("thrusts, accels and masses must have one common length")
    if np.any(masses <= 0) or np.any(thrusts <= 0) or np.any(accels <= 0):
        raise ValueError("thrusts, accelerations and masses must be positive")
    params_b = _cells_params(base, thrusts, masses)
    mission_b = _cells_missions(accels, hold_time, dtype)
    out = _evaluate_batch(params_b, gains, mission_b, controller, cfg, crit)
    return {k: np.asarray(v) for k, v in out.items()}


def surface_config(hold_time: float, controller, dt: float = 1e-3, log_dt: float = 0.05) -> SimConfig:
    """SimConfig for the one-edge mission: 15 s edge + ``hold_time``, logged every ``log_dt`` s."""
    k = controller.control_every
    log_every = max(k, int(round(log_dt / dt)) // k * k)
    return SimConfig(dt=dt, duration=15.0 + float(hold_time), log_every=log_every)


# ----------------------------------------------------------------------------------------------------------
# Simulated surfaces.


class Surface(NamedTuple):
    """A simulated critical-mass surface of one controller (arrays NumPy, kg unless stated).

    Attributes:
      controller: name.  thrusts: (T,) total thrust limits U1_max, N.  accels: (A,) peak accelerations, m/s^2.
      m_cm: (T, A) largest load mass found to meet the mission with the default criterion (altitude held);
        0 where even ``m_range[0]`` fails.  m_cm_upper: (T, A) the lightest mass found to fail above it
        (the true value lies in [m_cm, m_cm_upper]); nan where nothing in ``m_range`` failed (censored).
      m_cm_xy, m_cm_xy_upper: the same for the horizontal-only criterion.
      analytic: (T, A) :func:`critical_motion_mass`.  hover: (T,) :func:`hover_limit`.
      method: 'grid' or 'bisect'.  m_range: (m_min, m_max) searched.  n_runs: closed loops run.
      wall_s: wall time including compilation, s.  criterion: the :class:`Criterion`.
      m_cm_unlimited, m_cm_unlimited_upper: (A,) the same search without a thrust limit (rotor speed
        unbounded; nan if not computed): what the controller's own robustness allows, the ceiling the
        thrust-limited surface cannot exceed.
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


def _grid_result(passed, masses):
    """(m_cm, upper) from pass flags (..., n) on an ascending mass grid: the largest mass below the first
    failure (0 if the lightest fails; the heaviest, upper nan, if none fails)."""
    n = masses.shape[0]
    fail = ~passed
    first_fail = np.where(fail.any(-1), np.argmax(fail, -1), n)
    m_cm = np.where(first_fail > 0, masses[np.maximum(first_fail - 1, 0)], 0.0)
    upper = np.where(first_fail < n, masses[np.minimum(first_fail, n - 1)], np.nan)
    return m_cm, upper


def simulated_surface(controller, gains, thrusts, accels, *, name: str | None = None, method: str = "bisect",
                      m_range=None, n_mass: int = 24, iters: int = 6, n_probe: int = 10, hold_time: float = 10.0,
                      crit: Criterion = Criterion(), dt: float = 1e-3, base_params: Params | None = None,
                      dtype=None, verbose: bool = False, unlimited: bool = True) -> Surface:
    """Simulated critical motion mass of ``controller`` on the (thrust limit x acceleration) grid.

    Args:
      thrusts: (T,) total thrust limits U1_max, N.  accels: (A,) peak accelerations of the scaled
        one-edge mission (:func:`scaled_mission`), m/s^2.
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

    Returns:
      :class:`Surface`.
    """
    import time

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
    base = base_params if base_params is not None else make_params(0.1, dtype=dtype)
    g0, mq = float(base.gravity), float(base.quad_mass)
    if m_range is None:
        m_range = (0.005, 1.25 * (float(thrusts.max()) / g0 - mq))
    m_min, m_max = (float(v) for v in m_range)
    if not (0 < m_min < m_max and math.isfinite(m_max)):
        raise ValueError(f"mass range must satisfy 0 < m_min < m_max, got {m_range}")
    cfg = surface_config(hold_time, controller, dt)
    t0 = time.perf_counter()
    n_lim = thrusts.size
    if unlimited:
        thrusts = np.concatenate([thrusts, [np.inf]])
    T, A = thrusts.size, accels.size
    tt, aa = np.meshgrid(thrusts, accels, indexing="ij")  # (T, A)

    def run(th, ac, ms):
        return evaluate_cells(controller, gains, th, ac, ms, base_params=base, hold_time=hold_time, config=cfg,
                              crit=crit, dtype=dtype)

    if method == "grid":
        if n_mass < 2:
            raise ValueError("n_mass must be >= 2")
        masses = np.linspace(m_min, m_max, int(n_mass))
        th = np.repeat(tt.ravel(), masses.size)
        ac = np.repeat(aa.ravel(), masses.size)
        ms = np.tile(masses, T * A)
        out = run(th, ac, ms)
        p_full = out["pass"].reshape(T, A, -1)
        p_xy = out["pass_xy"].reshape(T, A, -1)
        m_cm, m_up = _grid_result(p_full, masses)
        m_xy, m_xy_up = _grid_result(p_xy, masses)
        n_runs = ms.size
        for label, p in (("altitude held", p_full), ("horizontal", p_xy)):
            fail = ~p
            nonmono = np.any(fail[..., :-1] & p[..., 1:])  # a pass above a failure
            if nonmono and verbose:
                print(f"[{name}] note: pass/fail not monotone in the mass somewhere ({label})")
    else:
        if iters < 0 or n_probe < 2:
            raise ValueError("need iters >= 0 and n_probe >= 2")
        # 1) coarse probe: n_probe masses per cell, one call; both criteria read from the same runs
        probes = np.geomspace(m_min, m_max, int(n_probe))
        out = run(np.repeat(tt.ravel(), probes.size), np.repeat(aa.ravel(), probes.size),
                  np.tile(probes, T * A))
        n_runs = T * A * probes.size
        passed = np.stack([out["pass"].reshape(T * A, -1), out["pass_xy"].reshape(T * A, -1)])  # (2, TA, P)
        any_pass = passed.any(-1)
        k = np.where(any_pass, probes.size - 1 - np.argmax(passed[..., ::-1], -1), 0)  # largest passing probe
        censored = any_pass & (k == probes.size - 1)
        lo = probes[k]
        hi = probes[np.minimum(k + 1, probes.size - 1)]
        # 2) vectorised bisection between the largest passing probe and the next one: every cell and both
        #    criteria in one call per halving (criterion-0 slots first)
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
        m_cm, m_xy = res[0].reshape(T, A), res[1].reshape(T, A)
        m_up, m_xy_up = up[0].reshape(T, A), up[1].reshape(T, A)
        if verbose:
            for c, label in enumerate(("altitude held", "horizontal")):
                p = passed[c]
                if np.any(~p[:, :-1] & p[:, 1:]):
                    print(f"[{name}] note: a probe passes above a failing one ({label}): m_cm is the "
                          f"largest passing mass", flush=True)
    wall = time.perf_counter() - t0
    thrusts = thrusts[:n_lim]
    if unlimited:
        unl, unl_up = m_cm[n_lim], m_up[n_lim]
    else:
        unl = unl_up = np.full(A, np.nan)
    m_cm, m_up, m_xy, m_xy_up = (x[:n_lim] for x in (m_cm, m_up, m_xy, m_xy_up))
    tt, aa = tt[:n_lim], aa[:n_lim]
    analytic = np.asarray(critical_motion_mass(tt, aa, mq, g0))
    hover = np.asarray(hover_limit(thrusts, mq, g0))
    if verbose:
        print(f"[{name}] {n_runs} closed loops x {cfg.duration:g} s ({method}) in {wall:.1f} s", flush=True)
    return Surface(name or getattr(controller, "name", "?"), thrusts, accels, m_cm, m_up, m_xy, m_xy_up,
                   analytic, hover, method, (m_min, m_max), int(n_runs), wall, crit, unl, unl_up)


SURFACE_COLUMNS = ("controller", "u1_max_N", "accel_mps2", "m_cm_sim_kg", "m_cm_sim_upper_kg", "m_cm_xy_kg",
                   "m_cm_xy_upper_kg", "m_cm_analytic_kg", "hover_limit_kg", "method", "note")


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
                    "method": s.method, "note": "; ".join(notes),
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
                })
    return rows


def write_csv(rows, path, columns=None) -> str:
    """Write dict rows to ``path`` (atomic rename); floats with 6 significant digits."""
    columns = columns or (tuple(rows[0]) if rows else ())
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as fh:
        fh.write(buf.getvalue())
    os.replace(tmp, path)
    return path


def plot_surfaces(surfaces, path) -> str:
    """PNG: one column per controller, rows = criterion (altitude held / horizontal only); the simulated
    m_cm filled (contour, or cells where the grid is too small for contours), the analytic m_cm as
    labelled contour lines."""
    from matplotlib.figure import Figure  # no pyplot: leaves the caller's backend (e.g. a notebook's) alone

    n = len(surfaces)
    fig = Figure(figsize=(4.6 * n + 1.2, 8.2))
    axes = fig.subplots(2, n, squeeze=False)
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
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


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
    import matplotlib
    from matplotlib.figure import Figure  # no pyplot: leaves the caller's backend (e.g. a notebook's) alone

    n = len(surfaces)
    fig = Figure(figsize=(5.0 * n, 4.4))
    axes = fig.subplots(1, n, squeeze=False)
    for c, s in enumerate(surfaces):
        ax = axes[0, c]
        cmap = matplotlib.colormaps["plasma"]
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
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


# ----------------------------------------------------------------------------------------------------------
# Fig. 12: stage 1 only, 0.5 vs 0.55 kg, with the thrust limit that makes the analytic m_cm = 0.5 kg.


def fig12_thrust(m_cm: float = 0.5, accel: float = PAPER_ACCEL) -> float:
    """The thrust limit the paper's Fig. 12 implies: analytic m_cm(U1_max, 0.032) = 0.5 kg -> 14.7151 N."""
    return float(thrust_for_critical_mass(m_cm, accel))


def fig12_mission(duration: float = 75.0, accel: float = PAPER_ACCEL, dtype=None) -> Mission:
    """Stage 1 of the square (1 m along +x in 15 s at the paper's 0.032 m/s^2; scaled to ``accel``:
    31.25 a m), then hover until ``duration`` s."""
    if not duration > 15.0:
        raise ValueError(f"duration must exceed the 15 s edge, got {duration}")
    return scaled_mission(accel, float(duration) - 15.0, dtype)


FIG12_COLUMNS = ("controller", "accel_mps2", "u1_max_N", "load_mass_kg", "analytic_a_cm_mps2",
                 "analytic_m_cm_kg", "hover_limit_kg", "lag_at_15s_m", "max_lag_m", "time_lag_at_15s_s",
                 "first_reach_s", "arrival_s", "e_max_xy_m", "max_sink_m", "sink_at_end_m", "status",
                 "status_text")


def _lag_summary(log, radius: float):
    """Fig. 12 numbers of one run (NumPy log): lag of x behind the reference, arrival, sink."""
    t = np.asarray(log.t)
    x = np.asarray(log.quad_pos)[:, 0]
    xr = np.asarray(log.ref_pos)[:, 0]
    z_err = np.asarray(log.ref_pos)[:, 2] - np.asarray(log.quad_pos)[:, 2]
    dest = xr[-1]
    dist = np.hypot(x - dest, np.asarray(log.quad_pos)[:, 1] - np.asarray(log.ref_pos)[-1, 1])
    i15 = int(np.argmin(np.abs(t - 15.0)))
    lag15 = float(xr[i15] - x[i15])
    # time lag: how long ago the reference was where the vehicle is at 15 s (reference monotone on [0, 15])
    m = t <= 15.0
    t_at = float(np.interp(x[i15], xr[m], t[m])) if x[i15] <= xr[m][-1] else 15.0
    inside = dist <= radius
    first = float(t[np.argmax(inside)]) if inside.any() else math.inf
    outside = ~inside
    if not outside[-1]:
        arrival = float(t[np.nonzero(outside)[0][-1] + 1]) if outside.any() else float(t[0])
    else:
        arrival = math.inf
    return {
        "lag_at_15s_m": lag15, "max_lag_m": float(np.max(xr - x)), "time_lag_at_15s_s": 15.0 - t_at,
        "first_reach_s": first, "arrival_s": arrival,
        "e_max_xy_m": float(np.max(np.hypot(xr - x, np.asarray(log.ref_pos)[:, 1] - np.asarray(log.quad_pos)[:, 1]))),
        "max_sink_m": float(np.max(z_err)), "sink_at_end_m": float(z_err[-1]),
    }


def fig12_experiment(controllers: dict, masses=(0.5, 0.55), thrusts=None, duration: float = 75.0,
                     dt: float = 1e-3, radius_frac: float = 0.02, accel: float = PAPER_ACCEL, dtype=None,
                     log_dt: float = 0.02):
    """The Fig. 12 experiment for every controller: all (thrust limit, mass) pairs in one batched call.

    Args:
      controllers: name -> (Controller, gains).
      masses: load masses, kg (0.5, 0.55).
      thrusts: total thrust limits U1_max, N; default (:func:`fig12_thrust` ``(0.5, accel)``, the limit
        that makes the analytic m_cm 0.5 kg (14.7151 N at the paper's 0.032 m/s^2), and the default
        15.696 N = (m_q + M_max) g, with which 0.55 kg can hover).
      radius_frac: arrival radius as a fraction of the edge (2 cm on the paper's 1 m).  Arrival time =
        the first time after which the vehicle stays within the radius of the destination (horizontal);
        ``first_reach_s`` = the first time within it (the paper's "reaches the final destination around
        19 s").
      accel: peak acceleration of the edge, m/s^2 (the paper's 0.032; larger values scale the edge,
        :func:`scaled_mission`, where the window between hovering and a_cm is wide enough to see a lag).

    Returns:
      (rows, logs): ``rows`` a list of dicts (keys :data:`FIG12_COLUMNS`), ``logs`` a dict
      (name, thrust, mass) -> single-run Log (NumPy).
    """
    from .metrics import episodes
    from .params import default_rotor_speed_max
    from .sweep import batch_params, hover_states, run_batch, slice_log

    if thrusts is None:
        thrusts = (fig12_thrust(0.5, accel), 4.0 * TABLE1["thrust_coeff"] * default_rotor_speed_max() ** 2)
    thrusts = [float(u) for u in thrusts]
    masses = [float(m) for m in masses]
    mission = fig12_mission(duration, accel, dtype)
    radius = radius_frac * float(mission.edge_length)
    base = make_params(masses[0], dtype=dtype)
    pairs = [(u, m) for u in thrusts for m in masses]
    w = [math.sqrt(u / (4.0 * float(base.thrust_coeff))) for u, _ in pairs]
    params_b = batch_params(base, load_mass=np.array([m for _, m in pairs]), rotor_speed_max=np.array(w))
    s0 = hover_states(params_b, mission)
    rows, logs = [], {}
    for name, (ctrl, gains) in controllers.items():
        k = ctrl.control_every
        cfg = SimConfig(dt=dt, duration=float(duration), log_every=max(k, int(round(log_dt / dt)) // k * k))
        eps = episodes(mission, cfg.duration)
        res = run_batch(params_b, gains, mission, s0, ctrl, cfg, episodes=eps, keep_log=True)
        status = np.asarray(res.status)
        for i, (u, m) in enumerate(pairs):
            log = slice_log(res.log, i)
            logs[(name, u, m)] = log
            row = {"controller": name, "accel_mps2": float(accel), "u1_max_N": u, "load_mass_kg": m,
                   "analytic_a_cm_mps2": float(critical_acceleration(m, u)),
                   "analytic_m_cm_kg": float(critical_motion_mass(u, accel)),
                   "hover_limit_kg": float(hover_limit(u)), "status": int(status[i]),
                   "status_text": plant.describe_status(int(status[i]))}
            row.update(_lag_summary(log, radius))
            rows.append(row)
    return rows, logs


def plot_fig12(rows, logs, path) -> str:
    """PNG: one column per controller; top: x (m) against time with the reference (Fig. 12), bottom:
    altitude error z_ref - z (m); one line per (thrust limit, load mass)."""
    from matplotlib.figure import Figure  # no pyplot: leaves the caller's backend (e.g. a notebook's) alone

    names = list(dict.fromkeys(r["controller"] for r in rows))
    fig = Figure(figsize=(5.2 * len(names), 7.5))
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
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


# ----------------------------------------------------------------------------------------------------------
# Loads that change in flight: drop (or pickup) time x mass, the controllers not told.


def change_schedules(change_times, masses, residual: float = 0.005, kind: str = "drop", end: float = 75.0,
                     dtype=None):
    """Batched :class:`~quadload_jax.rollout.LoadSchedule` (leaves (B, 4)) for every carried mass: first a
    baseline (no change), then one member per change time.

    ``kind='drop'``: ``m`` until t_c, then ``residual`` (kg; the paper's 0.005 kg stands for "no load");
    ``kind='pickup'``: ``residual`` until t_c, then ``m``.

    Returns:
      (schedules, meta): meta is a dict of (B,) NumPy arrays ``mass`` (the carried mass), ``t_change``
      (nan for a baseline), ``initial_mass``.
    """
    if kind not in ("drop", "pickup"):
        raise ValueError(f"kind must be 'drop' or 'pickup', got {kind!r}")
    change_times = [float(t) for t in change_times]
    masses = [float(m) for m in masses]
    if not masses or not change_times:
        raise ValueError("need at least one mass and one change time")
    for m in masses + [float(residual)]:
        if not (math.isfinite(m) and m > 0):
            raise ValueError(f"load masses must be positive and finite (kg), got {m}")
    for t in change_times:
        if not (math.isfinite(t) and 0 < t < end):
            raise ValueError(f"change times must lie inside (0, {end:g}) s, got {t}")
    times, ms, meta = [], [], {"mass": [], "t_change": [], "initial_mass": []}
    for m in masses:
        before, after = (m, residual) if kind == "drop" else (residual, m)
        times.append((0.0, end, end, end))
        ms.append((before,) * 4)
        meta["mass"].append(m)
        meta["t_change"].append(math.nan)
        meta["initial_mass"].append(before)
        for tc in change_times:
            times.append((0.0, tc, tc, tc))
            ms.append((before, before, after, after))
            meta["mass"].append(m)
            meta["t_change"].append(tc)
            meta["initial_mass"].append(before)
    sched = LoadSchedule(jnp.asarray(times, dtype), jnp.asarray(ms, dtype))
    return sched, {k: np.asarray(v, float) for k, v in meta.items()}


RECOVERY_METRICS = ("peak_err_xy_m", "peak_err_z_m", "z_jump_m", "t_smax_s", "t_settle_rel_s", "t_settle_z_s",
                    "swing_peak_deg")


def recovery_metrics(log, t_change: float, window: float, band_deg: float = 0.2, z_band: float = 0.02,
                     cable_length: float = 0.5, gravity: float = GRAVITY) -> dict:
    """Recovery of one run (NumPy log) over [t_change, t_change + window):

    * ``peak_err_xy_m``: max horizontal error |p_xy,ref - p_xy|; ``peak_err_z_m``: max |z_ref - z|;
      ``z_jump_m``: max |z - z(t_change)| (the altitude excursion the change causes).
    * ``t_smax_s``: the paper's stabilisation time applied to the change: after the window's peak |roll|
      (|pitch|), the first sample back within +-band_deg, minus t_change (0 if the angle never leaves the
      band, the window length if it never returns); the larger of roll and pitch.
    * ``t_settle_rel_s``: NOTES.md's settling: the last exit of the tilt relative to the quasi-static tilt
      the reference demands (phi + atan(a_y,ref/g), theta - atan(a_x,ref/g)) from +-band_deg, minus
      t_change (0 if never outside).
    * ``t_settle_z_s``: last exit of z_ref - z from +-z_band around its value at the end of the window
      (a controller that keeps sinking never settles: the window length).
    * ``swing_peak_deg``: max cable angle.
    Censored at the window (and at the end of the run).
    """
    t = np.asarray(log.t)
    dt = float(t[1] - t[0]) if t.size > 1 else 0.0
    w = (t >= t_change) & (t < t_change + window)
    if not w.any():
        return {k: math.nan for k in RECOVERY_METRICS}
    t_w = t[w]
    span = float(t_w[-1] + dt - t_change)
    pos, ref = np.asarray(log.quad_pos)[w], np.asarray(log.ref_pos)[w]
    e_xy = np.hypot(ref[:, 0] - pos[:, 0], ref[:, 1] - pos[:, 1])
    e_z = ref[:, 2] - pos[:, 2]
    eul = np.degrees(np.asarray(log.euler)[w, :2])
    acc = np.asarray(log.ref_acc)[w]
    tilt_ref = np.degrees(np.stack([-np.arctan(acc[:, 1] / gravity), np.arctan(acc[:, 0] / gravity)], -1))

    def last_exit(dev):
        out = dev > 0
        return float(t_w[np.nonzero(out)[0][-1]] + dt - t_change) if out.any() else 0.0

    def paper_time(a):
        a = np.abs(a)
        if a.max() <= band_deg:
            return 0.0
        k = int(np.argmax(a))
        back = np.nonzero(a[k:] <= band_deg)[0]
        return float(t_w[k + back[0]] - t_change) if back.size else span

    rs = np.hypot(*np.asarray(log.cable)[w].T)
    return {
        "peak_err_xy_m": float(e_xy.max()),
        "peak_err_z_m": float(np.abs(e_z).max()),
        "z_jump_m": float(np.abs(pos[:, 2] - pos[0, 2]).max()),
        "t_smax_s": max(paper_time(eul[:, 0]), paper_time(eul[:, 1])),
        "t_settle_rel_s": last_exit(np.abs(eul - tilt_ref).max(-1) - band_deg),
        "t_settle_z_s": last_exit(np.abs(e_z - e_z[-1]) - z_band),
        "swing_peak_deg": float(np.degrees(np.arcsin(np.clip(rs / cable_length, 0, 1))).max()),
    }


RECOVERY_COLUMNS = ("controller", "kind", "load_mass_kg", "residual_kg", "change_time_s", "window_s") + \
    RECOVERY_METRICS + tuple(f"{k}_base" for k in RECOVERY_METRICS) + ("status", "status_text")


#: Default change times on the square mission, s: edge 1 cruising and braking, edge 2 accelerating and
#: cruising, the final hover.  (Times 15 s apart are equivalent by the square's symmetry; none in the first
#: seconds, where the controllers, which know only m_q, are still taking up the load's weight.)
DROP_TIMES = (7.5, 13.5, 16.0, 22.0, 62.0)


def drop_sweep(controllers: dict, change_times=DROP_TIMES, masses=(0.1, 0.3, 0.5),
               residual: float = 0.005, kind: str = "drop", mission: Mission | None = None,
               base_params: Params | None = None, window: float = 10.0, dt: float = 1e-3,
               log_dt: float = 0.01, band_deg: float = 0.2, dtype=None):
    """Load changes in flight (the controllers are not told): for every controller one batched call
    (:func:`~quadload_jax.sweep.run_batch` with batched schedules) over change time x carried mass, plus a
    no-change baseline per mass; recovery measured by :func:`recovery_metrics` over ``window`` s after
    the change, the baseline's over the same window beside it (``*_base``: what the mission itself
    causes there).

    Args:
      controllers: name -> (Controller, gains).
      mission: default the paper's square (75 s).

    Returns:
      (rows, logs, meta): ``rows`` list of dicts (:data:`RECOVERY_COLUMNS`, one per controller x mass x
      change time); ``logs`` name -> batched Log (NumPy, leading axis B, see :func:`change_schedules`);
      ``meta`` the schedule metadata.
    """
    from .metrics import episodes
    from .mission import mission_duration
    from .sweep import batch_params, hover_states, run_batch, slice_log

    mission = mission if mission is not None else square_mission(dtype=dtype)
    end = mission_duration(mission)
    sched, meta = change_schedules(change_times, masses, residual, kind, end, dtype)
    base = base_params if base_params is not None else make_params(float(masses[0]), dtype=dtype)
    params_b = batch_params(base, load_mass=meta["initial_mass"])
    s0 = hover_states(params_b, mission)
    rows, logs = [], {}
    for name, (ctrl, gains) in controllers.items():
        k = ctrl.control_every
        cfg = SimConfig(dt=dt, duration=end, log_every=max(k, int(round(log_dt / dt)) // k * k))
        eps = episodes(mission, cfg.duration)
        res = run_batch(params_b, gains, mission, s0, ctrl, cfg, episodes=eps, keep_log=True, band_deg=band_deg,
                        load_schedule=sched, batch_schedule=True)
        log_np = jax.tree_util.tree_map(np.asarray, res.log)
        logs[name] = log_np
        status = np.asarray(res.status)
        for i in range(meta["mass"].size):
            tc = meta["t_change"][i]
            if math.isnan(tc):
                continue
            j = int(np.nonzero((meta["mass"] == meta["mass"][i]) & np.isnan(meta["t_change"]))[0][0])
            kw = dict(cable_length=float(base.cable_length), gravity=float(base.gravity))
            rec = recovery_metrics(slice_log(log_np, i), tc, window, band_deg, **kw)
            rec_b = recovery_metrics(slice_log(log_np, j), tc, window, band_deg, **kw)
            row = {"controller": name, "kind": kind, "load_mass_kg": float(meta["mass"][i]),
                   "residual_kg": float(residual),
                   "change_time_s": float(tc), "window_s": float(min(window, end - tc)), **rec,
                   **{f"{k}_base": v for k, v in rec_b.items()}, "status": int(status[i]),
                   "status_text": plant.describe_status(int(status[i]))}
            rows.append(row)
    return rows, logs, meta


def plot_recovery(rows, logs, meta, path, mass: float | None = None, change_time: float | None = None) -> str:
    """PNG, 2 x 2: (a) altitude change z(t) - z(t_c) and (b) horizontal error against time around one
    change (``mass``, ``change_time``: default the heaviest mass and the middle change time), one line per
    controller, the no-change baseline dotted; (c) altitude settling time and (d) peak horizontal error
    after the change, against the change time, one line per controller x mass."""
    import matplotlib
    from matplotlib.figure import Figure  # no pyplot: leaves the caller's backend (e.g. a notebook's) alone

    names = list(logs)
    masses = sorted(set(meta["mass"].tolist()))
    tcs = sorted(set(t for t in meta["t_change"].tolist() if not math.isnan(t)))
    mass = masses[-1] if mass is None else mass
    change_time = tcs[len(tcs) // 2] if change_time is None else change_time
    i = int(np.nonzero((meta["mass"] == mass) & (meta["t_change"] == change_time))[0][0])
    j = int(np.nonzero((meta["mass"] == mass) & np.isnan(meta["t_change"]))[0][0])
    fig = Figure(figsize=(12, 8))
    axes = fig.subplots(2, 2)
    cols = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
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
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


# ----------------------------------------------------------------------------------------------------------
# CLI: ``quadload critical-mass``.

_CM_DESCRIPTION = ("critical motion mass: simulated surfaces (thrust limit x mission acceleration) beside the "
                   "paper's formula, the Fig. 12 experiment and (optionally) loads dropped in flight")


def add_critical_mass_parser(subparsers):
    """Add ``critical-mass`` to ``subparsers`` (an argparse sub-parser action whose parser_class raises
    :class:`quadload_jax.cli.CLIError`); returns the new parser."""
    from ._legacy_cli import DT_MAX, _finite_float

    p = subparsers.add_parser("critical-mass", help=_CM_DESCRIPTION, description=_CM_DESCRIPTION)
    p.add_argument("--controllers", default="pd,smc,mpc",
                   help="comma-separated: pd,smc,mpc (variants smc-sat, smc-tanh, mpc-plain)")
    p.add_argument("--out", required=True, help="output directory (created)")
    p.add_argument("--thrusts", default="12:20:5",
                   help="total thrust limits U1_max, N: a comma list or start:stop:count (12:20:5)")
    p.add_argument("--accels", default="0.032,0.5,1,2,3,4",
                   help="peak mission accelerations, m/s^2 (the 1 m / 15 s edge scaled), comma list or "
                        "start:stop:count (0.032,0.5,1,2,3,4)")
    p.add_argument("--method", choices=("bisect", "grid"), default="bisect",
                   help="per cell: geometric probe + vectorised bisection (default), or a dense mass grid")
    p.add_argument("--probes", type=int, default=10, help="bisect: probe masses per cell (10)")
    p.add_argument("--iters", type=int, default=6, help="bisect: halvings after the probe (6)")
    p.add_argument("--mass-points", type=int, default=24, help="grid: masses per cell (24)")
    p.add_argument("--mass-range", default=None,
                   help="MIN:MAX kg searched (default 0.005 : 1.25 x the hover limit of the largest thrust)")
    p.add_argument("--hold-time", type=_finite_float("--hold-time"), default=10.0,
                   help="hover after the 15 s edge, s (10)")
    p.add_argument("--arrive-window", type=_finite_float("--arrive-window"), default=2.0,
                   help="arrival no later than this after the reference arrives, s (2)")
    p.add_argument("--e-frac", type=_finite_float("--e-frac"), default=0.1,
                   help="horizontal error tolerance as a fraction of the edge (0.1; at least 0.1 m)")
    p.add_argument("--no-unlimited", action="store_true", help="skip the no-thrust-limit reference row")
    p.add_argument("--no-fig12", action="store_true", help="skip the Fig. 12 experiment")
    p.add_argument("--fig12-duration", type=_finite_float("--fig12-duration"), default=75.0,
                   help="Fig. 12 run length, s (75)")
    p.add_argument("--recovery", action="store_true",
                   help="also drop the load in flight (square mission): drop time x mass, recovery table")
    p.add_argument("--drop-times", default=",".join(f"{t:g}" for t in DROP_TIMES),
                   help="recovery: drop times, s (7.5,13.5,16,22,62: cruising and braking along x, "
                        "accelerating and cruising along y, hovering)")
    p.add_argument("--drop-masses", default="0.1,0.3,0.5", help="recovery: carried masses, kg")
    p.add_argument("--dt", type=_finite_float("--dt"), default=1e-3, help=f"physics step, s (1e-3; <= {DT_MAX})")
    p.add_argument("--switching", choices=("sign", "sat", "tanh"), default=None,
                   help="SMC switching function (default sign, the paper's)")
    p.add_argument("--x64", action="store_true", help="float64 (default float32)")
    return p


def _float_list(text: str, option: str, positive: bool = True) -> list:
    """A comma list or start:stop:count of finite values (> 0 if ``positive``); CLIError if bad."""
    from ._legacy_cli import CLIError
    from .grid import GridError, parse_values

    try:
        return list(parse_values("".join(text.split()), option, positive=positive))
    except GridError as e:
        raise CLIError(str(e)) from None


def _atomic_png(path, plot_fn):
    tmp = path + ".tmp.png"
    try:
        plot_fn(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def cmd_critical_mass(args) -> int:
    """Run ``quadload critical-mass``: writes ``critical_mass_surface.csv``, ``critical_mass_surface.png``,
    ``critical_mass_lines.png``, ``fig12.csv``, ``fig12.png`` (and ``recovery.csv``, ``recovery.png`` with
    ``--recovery``) into ``--out``; raises :class:`quadload_jax.cli.CLIError` on bad input."""
    import time

    from ._legacy_cli import DT_MAX, CLIError, _controller, check_output_dir

    names = [n.strip() for n in args.controllers.split(",") if n.strip()]
    if not names:
        raise CLIError("--controllers is empty")
    if len(set(names)) != len(names):
        raise CLIError(f"--controllers lists a controller twice: {args.controllers!r}")
    thrusts = _float_list(args.thrusts, "--thrusts")
    accels = _float_list(args.accels, "--accels")
    if not (0 < args.dt <= DT_MAX):
        raise CLIError(f"--dt must be in (0, {DT_MAX}] s, got {args.dt}")
    if not (args.hold_time > 0):
        raise CLIError(f"--hold-time must be > 0 s, got {args.hold_time}")
    if not (args.arrive_window >= 0):
        raise CLIError(f"--arrive-window must be >= 0 s, got {args.arrive_window}")
    if not (args.e_frac > 0):
        raise CLIError(f"--e-frac must be > 0, got {args.e_frac}")
    if args.probes < 2 or args.iters < 0 or args.mass_points < 2:
        raise CLIError("need --probes >= 2, --iters >= 0 and --mass-points >= 2")
    m_range = None
    if args.mass_range is not None:
        try:
            lo, hi = (float(x) for x in args.mass_range.split(":"))
        except ValueError:
            raise CLIError(f"--mass-range must be MIN:MAX (kg), got {args.mass_range!r}") from None
        if not (0 < lo < hi and math.isfinite(hi)):
            raise CLIError(f"--mass-range must satisfy 0 < MIN < MAX, got {args.mass_range!r}")
        m_range = (lo, hi)
    if not args.no_fig12 and not (args.fig12_duration > 15.0):
        raise CLIError(f"--fig12-duration must exceed the 15 s edge, got {args.fig12_duration}")
    drop_times = drop_masses = None
    if args.recovery:
        drop_times = _float_list(args.drop_times, "--drop-times")
        drop_masses = _float_list(args.drop_masses, "--drop-masses")
        if max(drop_times) >= 75.0:
            raise CLIError("--drop-times must lie inside the 75 s square mission")
    out = check_output_dir(args.out)

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float64 if args.x64 else jnp.float32
    controllers = {n: _controller(args, n) for n in names}  # refuses unknown names; MPC built for --dt
    if drop_masses is not None:
        heavy = max(drop_masses)
        if heavy > float(hover_limit(4.0 * TABLE1["thrust_coeff"] * _default_w() ** 2)):
            raise CLIError(f"--drop-masses: {heavy} kg is beyond what the default rotors can lift (0.6 kg)")
    crit = Criterion(e_frac=args.e_frac, arrive_window=args.arrive_window)
    os.makedirs(out, exist_ok=True)
    written = []
    t_all = time.perf_counter()
    surfaces = []
    for n, (ctrl, gains) in controllers.items():
        s = simulated_surface(ctrl, gains, thrusts, accels, name=n, method=args.method, m_range=m_range,
                              n_mass=args.mass_points, iters=args.iters, n_probe=args.probes,
                              hold_time=args.hold_time, crit=crit, dt=args.dt, dtype=dtype, verbose=True,
                              unlimited=not args.no_unlimited)
        surfaces.append(s)
        written.append(write_csv(surface_rows(surfaces), os.path.join(out, "critical_mass_surface.csv"),
                                 SURFACE_COLUMNS))
    print_surface_summary(surfaces)
    written.append(_atomic_png(os.path.join(out, "critical_mass_surface.png"), lambda p: plot_surfaces(surfaces, p)))
    written.append(_atomic_png(os.path.join(out, "critical_mass_lines.png"), lambda p: plot_surface_lines(surfaces, p)))
    if not args.no_fig12:
        rows, logs = fig12_experiment(controllers, duration=args.fig12_duration, dt=args.dt, dtype=dtype)
        written.append(write_csv(rows, os.path.join(out, "fig12.csv"), FIG12_COLUMNS))
        written.append(_atomic_png(os.path.join(out, "fig12.png"), lambda p: plot_fig12(rows, logs, p)))
        print_fig12(rows)
    if args.recovery:
        rows, logs, meta = drop_sweep(controllers, drop_times, drop_masses, dt=args.dt, dtype=dtype)
        written.append(write_csv(rows, os.path.join(out, "recovery.csv"), RECOVERY_COLUMNS))
        written.append(_atomic_png(os.path.join(out, "recovery.png"), lambda p: plot_recovery(rows, logs, meta, p)))
        print_recovery(rows)
    print(f"\n{time.perf_counter() - t_all:.1f} s; wrote " + ", ".join(sorted({os.path.basename(w) for w in written}))
          + f" in {out}")
    return 0


def _default_w():
    from .params import default_rotor_speed_max

    return default_rotor_speed_max()


def print_surface_summary(surfaces, file=None):
    """Text table: simulated m_cm (altitude held) | horizontal only | analytic, per cell."""
    import sys

    file = file or sys.stdout
    for s in surfaces:
        print(f"\n[{s.controller}] critical motion mass (kg): simulated (altitude held) / horizontal only / "
              f"analytic; {s.method}, {s.n_runs} runs, {s.wall_s:.1f} s", file=file)
        print("  U1_max (N) " + "".join(f"{'a = %g' % a:>22s}" for a in s.accels) + f"{'hover':>8s}", file=file)
        for i, u in enumerate(s.thrusts):
            cells = "".join(f"{s.m_cm[i, j]:7.3f}/{s.m_cm_xy[i, j]:6.3f}/{s.analytic[i, j]:6.3f}"
                            for j in range(s.accels.size))
            print(f"  {u:10.3f} {cells}{s.hover[i]:8.3f}", file=file)
        if np.any(np.isfinite(s.m_cm_unlimited)):
            cells = "".join(f"{s.m_cm_unlimited[j]:7.3f}{'+' if np.isnan(s.m_cm_unlimited_upper[j]) else ' '}"
                            f"{'':14s}" for j in range(s.accels.size))
            print(f"  {'no limit':>10s} {cells}   ('+': censored at {s.m_range[1]:.3g} kg)", file=file)


def print_fig12(rows, file=None):
    import sys

    file = file or sys.stdout
    print("\nFig. 12 (stage 1, 1 m in 15 s): lag x_ref - x at 15 s, time lag, first reach / arrival (2 cm), sink",
          file=file)
    for r in rows:
        print(f"  {r['controller']:>4s} U1_max {r['u1_max_N']:7.4f} N  m_L {r['load_mass_kg']:.2f} kg  "
              f"lag15 {r['lag_at_15s_m']:+9.4f} m  tlag {r['time_lag_at_15s_s']:5.2f} s  reach "
              f"{r['first_reach_s']:6.2f} s  arrive {r['arrival_s']:6.2f} s  sink {r['max_sink_m']:9.3f} m  "
              f"[{r['status_text']}]", file=file)


def print_recovery(rows, file=None):
    import sys

    file = file or sys.stdout
    print("\nRecovery after the change (baseline without change in brackets)", file=file)
    for r in rows:
        print(f"  {r['controller']:>4s} {r['kind']} {r['load_mass_kg']:.3g} kg at {r['change_time_s']:5.1f} s: "
              f"peak e_xy {r['peak_err_xy_m'] * 1e3:7.2f} ({r['peak_err_xy_m_base'] * 1e3:7.2f}) mm, "
              f"z jump {r['z_jump_m']:6.3f} m, t_settle_z {r['t_settle_z_s']:5.2f} s, "
              f"t_settle_rel {r['t_settle_rel_s']:5.2f} ({r['t_settle_rel_s_base']:5.2f}) s, "
              f"t_smax {r['t_smax_s']:5.2f} ({r['t_smax_s_base']:5.2f}) s", file=file)
