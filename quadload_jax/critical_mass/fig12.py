"""The Fig. 12 experiment: stage 1 of the square only (1 m along +x in 15 s at the paper's 0.032 m/s^2, or
the edge scaled to another peak acceleration), then hover; loads of 0.5 and 0.55 kg at the thrust limit
that makes the analytic m_cm 0.5 kg and at the default limit.  Lag of x behind the reference, arrival and
sink per run, all (thrust limit, mass) pairs of a controller in one batched call, on a plant preset (default
the paper's ideal vehicle; every run's key ``jax.random.PRNGKey(seed)``).
"""

from __future__ import annotations

import math

import numpy as np

from ..model import plant as plant_mod
from ..simulation.batch import batch_params, hover_states, run_batch, slice_log
from ..simulation.metrics import episodes as mission_episodes
from ..missions.square import Mission
from ..model.params import DEFAULT_TOTAL_THRUST, make_params, rotor_speed_for_thrust
from ..presets import PlantPreset, params_kwargs
from ..simulation.records import Conditions, Output
from ..simulation.rollout import SimConfig, log_every_steps
from .analytic import PAPER_ACCEL, critical_acceleration, critical_motion_mass, hover_limit, thrust_for_critical_mass
from .evaluate import plant_inputs, plant_of, scaled_mission


def fig12_thrust(m_cm: float = 0.5, accel: float = PAPER_ACCEL) -> float:
    """The thrust limit the paper's Fig. 12 implies: analytic m_cm(U1_max, 0.032) = 0.5 kg -> 14.7151 N."""
    return float(thrust_for_critical_mass(m_cm, accel))


def fig12_mission(duration: float = 75.0, accel: float = PAPER_ACCEL, dtype=None, settle_time: float = 0.0) -> Mission:
    """Stage 1 of the square (1 m along +x in 15 s at the paper's 0.032 m/s^2; scaled to ``accel``:
    31.25 a m), then hover until ``duration`` s of mission time, after ``settle_time`` s of hover."""
    if not duration > 15.0:
        raise ValueError(f"duration must exceed the 15 s edge, got {duration}")
    return scaled_mission(accel, float(duration) - 15.0, dtype, settle_time)


FIG12_COLUMNS = ("controller", "accel_mps2", "u1_max_N", "load_mass_kg", "analytic_a_cm_mps2",
                 "analytic_m_cm_kg", "hover_limit_kg", "lag_at_15s_m", "max_lag_m", "time_lag_at_15s_s",
                 "first_reach_s", "arrival_s", "e_max_xy_m", "max_sink_m", "sink_at_end_m", "status",
                 "status_text")


def _lag_summary(log, radius: float, settle: float = 0.0):
    """Fig. 12 numbers of one run (NumPy log): lag of x behind the reference, arrival, sink.  ``settle``:
    the mission's settle hover, s (the edge ends at ``settle + 15`` s; times are from the run's start)."""
    t = np.asarray(log.t)
    x = np.asarray(log.quad_pos)[:, 0]
    xr = np.asarray(log.ref_pos)[:, 0]
    z_err = np.asarray(log.ref_pos)[:, 2] - np.asarray(log.quad_pos)[:, 2]
    dest = xr[-1]
    dist = np.hypot(x - dest, np.asarray(log.quad_pos)[:, 1] - np.asarray(log.ref_pos)[-1, 1])
    t15 = settle + 15.0
    i15 = int(np.argmin(np.abs(t - t15)))
    lag15 = float(xr[i15] - x[i15])
    # time lag: how long ago the reference was where the vehicle is at the edge's end (reference monotone
    # on the edge [settle, settle + 15])
    m = (t <= t15) & (t >= settle)
    t_at = float(np.interp(x[i15], xr[m], t[m])) if x[i15] <= xr[m][-1] else t15
    inside = dist <= radius
    first = float(t[np.argmax(inside)]) if inside.any() else math.inf
    outside = ~inside
    if not outside[-1]:
        arrival = float(t[np.nonzero(outside)[0][-1] + 1]) if outside.any() else float(t[0])
    else:
        arrival = math.inf
    return {
        "lag_at_15s_m": lag15, "max_lag_m": float(np.max(xr - x)), "time_lag_at_15s_s": t15 - t_at,
        "first_reach_s": first, "arrival_s": arrival,
        "e_max_xy_m": float(np.max(np.hypot(xr - x, np.asarray(log.ref_pos)[:, 1] - np.asarray(log.quad_pos)[:, 1]))),
        "max_sink_m": float(np.max(z_err)), "sink_at_end_m": float(z_err[-1]),
    }


def fig12_experiment(controllers: dict, masses=(0.5, 0.55), thrusts=None, duration: float = 75.0,
                     dt: float = 1e-3, radius_frac: float = 0.02, accel: float = PAPER_ACCEL, dtype=None,
                     log_dt: float = 0.02, plant: PlantPreset | None = None, seed: int = 0,
                     settle_time: float = 0.0):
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
      plant: the plant preset (None: the paper's ideal vehicle); seed: every run's key is
        ``jax.random.PRNGKey(seed)``.  settle_time: hover before the edge, s (the run lasts
        ``settle_time + duration``; the reported times are from the run's start).

    Returns:
      (rows, logs): ``rows`` a list of dicts (keys :data:`FIG12_COLUMNS`), ``logs`` a dict
      (name, thrust, mass) -> single-run Log (NumPy).
    """
    if thrusts is None:
        thrusts = (fig12_thrust(0.5, accel), DEFAULT_TOTAL_THRUST)
    thrusts = [float(u) for u in thrusts]
    masses = [float(m) for m in masses]
    mission = fig12_mission(duration, accel, dtype, settle_time)
    radius = radius_frac * float(mission.edge_length)
    base = make_params(masses[0], dtype=dtype, **params_kwargs(plant_of(plant)))
    pairs = [(u, m) for u in thrusts for m in masses]
    w = [rotor_speed_for_thrust(u, float(base.thrust_coeff)) for u, _ in pairs]
    params_b = batch_params(base, load_mass=np.array([m for _, m in pairs]), rotor_speed_max=np.array(w))
    s0 = hover_states(params_b, mission)
    rows, logs = [], {}
    for name, (ctrl, gains) in controllers.items():
        model, _, env, key = plant_inputs(plant, ctrl, dt, dtype, seed)
        cfg = SimConfig(dt=dt, duration=float(duration) + float(settle_time),
                        log_every=log_every_steps(dt, ctrl.control_every, log_interval=log_dt), model=model)
        res = run_batch(params_b, gains, mission, s0, ctrl, cfg, Conditions(environment=env, key=key),
                        Output(mission_episodes(mission, cfg.duration)))
        status = np.asarray(res.status)
        for i, (u, m) in enumerate(pairs):
            log = slice_log(res.log, i)
            logs[(name, u, m)] = log
            row = {"controller": name, "accel_mps2": float(accel), "u1_max_N": u, "load_mass_kg": m,
                   "analytic_a_cm_mps2": float(critical_acceleration(m, u)),
                   "analytic_m_cm_kg": float(critical_motion_mass(u, accel)),
                   "hover_limit_kg": float(hover_limit(u)), "status": int(status[i]),
                   "status_text": plant_mod.describe_status(int(status[i]))}
            row.update(_lag_summary(log, radius, float(settle_time)))
            rows.append(row)
    return rows, logs

