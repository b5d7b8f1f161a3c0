"""Loads that change in flight (drop or pickup), the controllers not told: the batched schedules of change
time x carried mass, the recovery metrics of one run after the change, and the sweep that runs them (one
batched call per controller, a no-change baseline per mass beside it), on a plant preset (default the
paper's ideal vehicle; every run's key ``jax.random.PRNGKey(seed)``).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ..model import plant as plant_mod
from ..simulation.batch import batch_params, hover_states, run_batch, slice_log
from ..simulation.metrics import episodes as mission_episodes
from ..missions.square import Mission, mission_duration, quasi_static_tilt, square_mission
from ..model.params import GRAVITY, Params, make_params
from ..presets import PlantPreset, params_kwargs
from ..simulation.records import Conditions, Output
from ..simulation.rollout import SimConfig, log_every_steps
from ..missions.schedules import LoadSchedule
from .evaluate import plant_inputs, plant_of


#: Kinds of in-flight load change: the mass drops to a residual (the paper's stand-in for a drop), a mass is
#: picked up, or the cable is detached and the load falls (a hybrid or elastic cable only).
CHANGE_KINDS = ("drop", "pickup", "release")


def change_schedules(change_times, masses, residual: float = 0.005, kind: str = "drop", end: float = 75.0,
                     dtype=None):
    """Batched :class:`~quadload_jax.missions.schedules.LoadSchedule` (leaves (B, 4)) for every carried mass: first a
    baseline (no change), then one member per change time.

    ``kind='drop'``: ``m`` until t_c, then ``residual`` (kg; the paper's 0.005 kg stands for "no load");
    ``kind='pickup'``: ``residual`` until t_c, then ``m``; ``kind='release'``: ``m`` throughout (the cable is
    detached at t_c instead, :func:`drop_sweep`).

    Returns:
      (schedules, meta): meta is a dict of (B,) NumPy arrays ``mass`` (the carried mass), ``t_change``
      (nan for a baseline), ``initial_mass``.
    """
    if kind not in CHANGE_KINDS:
        raise ValueError(f"kind must be one of {', '.join(CHANGE_KINDS)}, got {kind!r}")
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
        before, after = {"drop": (m, residual), "pickup": (residual, m), "release": (m, m)}[kind]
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
    * ``t_settle_rel_s``: relative-tilt settling (``docs/model.md``, Metrics): the last exit of the tilt
      relative to the quasi-static tilt the reference demands (:func:`~quadload_jax.missions.square.quasi_static_tilt`)
      from +-band_deg, minus t_change (0 if never outside).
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
    tilt_ref = np.degrees(quasi_static_tilt(acc, gravity))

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
               log_dt: float = 0.01, band_deg: float = 0.2, dtype=None, plant: PlantPreset | None = None,
               seed: int = 0):
    """Load changes in flight (the controllers are not told): for every controller one batched call
    (:func:`~quadload_jax.simulation.batch.run_batch` with batched schedules) over change time x carried mass, plus a
    no-change baseline per mass; ``kind='release'`` detaches the cable at the change time instead (the load
    falls freely to the ground; batched release times, ``inf`` for the baselines; needs the plant's cable
    hybrid or elastic: ValueError for the rigid one, which cannot let go); recovery measured by :func:`recovery_metrics` over ``window`` s after
    the change, the baseline's over the same window beside it (``*_base``: what the mission itself
    causes there).

    Args:
      controllers: name -> (Controller, gains).
      mission: default the paper's square (75 s).  With a settle hover (``mission.settle_time`` s) the
        change times are mission time: the change happens ``settle_time`` s later in the run.
      base_params: default Table 1 with the preset's parameters.
      plant: the plant preset (None: the paper's ideal vehicle); seed: every run's key is
        ``jax.random.PRNGKey(seed)``.

    Returns:
      (rows, logs, meta): ``rows`` list of dicts (:data:`RECOVERY_COLUMNS`, one per controller x mass x
      change time); ``logs`` name -> batched Log (NumPy, leading axis B, see :func:`change_schedules`);
      ``meta`` the schedule metadata.
    """
    mission = mission if mission is not None else square_mission(dtype=dtype)
    end = mission_duration(mission)
    settle = float(mission.settle_time)
    change_times = [float(t) for t in change_times]
    for t in change_times:
        if not (math.isfinite(t) and 0 < t < end - settle):
            raise ValueError(f"change times must lie inside (0, {end - settle:g}) s of mission time, got {t}")
    sched, meta = change_schedules([t + settle for t in change_times], masses, residual, kind, end, dtype)
    release = None
    if kind == "release":
        if plant_of(plant).cable == "rigid":
            raise ValueError("a release needs a cable that can go slack (the plant's cable is rigid): "
                             "use a hybrid or elastic cable")
        release = jnp.asarray(np.where(np.isnan(meta["t_change"]), np.inf, meta["t_change"]), dtype)
    base = base_params if base_params is not None else make_params(float(masses[0]), dtype=dtype,
                                                                    **params_kwargs(plant_of(plant)))
    params_b = batch_params(base, load_mass=meta["initial_mass"])
    s0 = hover_states(params_b, mission)
    rows, logs = [], {}
    for name, (ctrl, gains) in controllers.items():
        model, _, env, key = plant_inputs(plant, ctrl, dt, dtype, seed)
        cfg = SimConfig(dt=dt, duration=end, log_every=log_every_steps(dt, ctrl.control_every, log_interval=log_dt),
                        model=model)
        res = run_batch(params_b, gains, mission, s0, ctrl, cfg,
                        Conditions(load_schedule=sched, environment=env, key=key, release_time=release),
                        Output(mission_episodes(mission, cfg.duration), True, band_deg),
                        batched=("load_schedule",) + (("release_time",) if release is not None else ()))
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
                   "change_time_s": float(tc - settle), "window_s": float(min(window, end - tc)), **rec,
                   **{f"{k}_base": v for k, v in rec_b.items()}, "status": int(status[i]),
                   "status_text": plant_mod.describe_status(int(status[i]))}
            rows.append(row)
    return rows, logs, meta

