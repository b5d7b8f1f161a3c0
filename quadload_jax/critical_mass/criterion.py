"""When a closed loop *meets* a critical-mass mission: :class:`Criterion` and :func:`run_summary`, the
traceable reduction of one run's log to a few scalars and two pass flags.

The criterion asks "can the vehicle fly this motion with this load": over the mission's *demanding
phases* (where the reference needs the most thrust: both acceleration phases of a horizontal edge, the
accelerating phase of a climb, the braking phase of a descent) the vehicle must achieve the commanded
acceleration (:func:`achievement`, ``accel_ratio``) without its collective thrust pinned at the limit
(``pinned_share``); its tracking error and its arrival are judged net of the steady altitude offset the
controller shows in the hold (:func:`explained_offset`: a controller that knows only m_q sags by
m_L g/(m_q K_pz), PD's 0.49 m per kg, by design, not for lack of thrust).  Definitions and numbers:
``docs/critical_mass.md`` (section 2).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..missions.library import mission_reference, motion_end, start_point
from ..model import plant as plant_mod
from ..model.params import GRAVITY


class Criterion(NamedTuple):
    """When a closed loop meets the one-edge mission (tolerances relative to the edge length D, so a scaled
    profile is judged alike in every cell; the acceleration and thrust tests are relative to the commanded
    acceleration and the cell's thrust limit).

    Attributes:
      e_frac, e_abs: tracking: max_t |p_ref - p| <= max(e_abs, e_frac D) (0.1 m, 0.1: 10 cm up to a 1 m
        edge, 10 % of longer edges); horizontal for the x edge, 3-D net of the explained altitude offset
        for a climb or descent.
      arrive_frac, arrive_abs: arrival radius max(arrive_abs, arrive_frac D) (0.05 m, 0.02: 5 cm up to a
        2.5 m edge; the SMC's 'sign' limit cycle alone is 1-3 cm).
      arrive_window: arrival no later than this many seconds after the reference arrives (end of the
        edge, 15 s); arrival time = the first time after which the vehicle stays within the arrival radius
        of the destination (horizontal distance; 3-D net of the explained offset for a climb or descent)
        until the end of the run.  (2 s; the paper's 0.55 kg case arrives 4 s late and is its example of a
        failure.)
      z_tol, vz_tol, drift_window: the default criterion (``pass``) also needs the altitude *held*: for the
        x edge max |z_ref - z| <= z_tol (1.0 m), for a climb or descent the steady offset of the hold
        |mean(z_ref - z) over the last drift window| <= z_tol; and |mean vertical speed| over the last
        ``drift_window`` (2 s) <= vz_tol (5 mm/s).  A bounded steady offset (the m_q-only PD's
        m_L g/(m_q K_pz), 0.49 m per kg) passes; sinking (thrust too small to hover, or the Table 2 SMC
        whose k_z is below the load's weight) fails.  The path-only criterion (``pass_xy``) is evaluated
        from the same runs.
      accel_ratio_min, accel_window: both criteria need the commanded acceleration achieved in every
        demanding phase: the largest acceleration the vehicle sustains over ``accel_window`` s (1 s)
        starting within the phase, along the reference's acceleration, is at least ``accel_ratio_min``
        (0.9) of the reference's own over the same windows (``accel_ratio``, :func:`achievement`; a lag
        of the response is no failure, an acceleration the vehicle cannot reach is).
      demand_frac: the demanding phases are the samples whose thrust demand per kg above hover,
        |a_ref + g e_z|^2 - g^2 = |a_ref|^2 + 2 g a_ref,z, is at least ``demand_frac`` (0.5) of its
        maximum over the run (m^2/s^4).
      pinned_share_max, thrust_tol: the default criterion needs the collective thrust off its limit:
        the share of the demanding phases' samples at which max(U1 commanded, U1 applied) >=
        (1 - thrust_tol) U1_max (0.1 %) is at most ``pinned_share_max`` (0.5) (``pinned_share``).
        U1_max = 4 b w_max^2 is the cell's thrust limit (inf: never pinned).
      Any fatal status bit (slack cable, load above the vehicle, non-finite state) fails both; the
      informational bits (saturation, tilt, below ground, and the priority mixer's 64 'thrust given up'
      and 128 'torque given up') do not.
      A library mission (:class:`~quadload_jax.critical_mass.evaluate.SurfaceMission`) is judged alike with
      D its extent (the largest distance of its reference from the start point: an edge's length, a
      circle's diameter), the destination its end point and the reference's arrival the end of its motion
      (the start of its final hover); a mission whose altitude reference moves is judged in 3-D
      (``vertical``), as a climb.
    """

    e_frac: float = 0.1
    e_abs: float = 0.1
    arrive_frac: float = 0.02
    arrive_abs: float = 0.05
    arrive_window: float = 2.0
    z_tol: float = 1.0
    vz_tol: float = 0.005
    drift_window: float = 2.0
    accel_ratio_min: float = 0.9
    accel_window: float = 1.0
    demand_frac: float = 0.5
    pinned_share_max: float = 0.5
    thrust_tol: float = 1e-3


def _beyond(err, offset):
    """``err`` less the part of it between 0 and ``offset`` (same units): what a steady offset does not
    explain (0 anywhere between no error and the offset)."""
    return err - jnp.clip(err, jnp.minimum(offset, 0.0), jnp.maximum(offset, 0.0))


def explained_offset(log, n_hold: int, z_tol: float):
    """The steady altitude offset of the hold: mean(z_ref - z) over the last ``n_hold`` log samples, m
    (positive: below the reference; PD's m_L g/(m_q K_pz)), and the part of it the criterion lets
    explain the tracking error: clipped to +-``z_tol`` m."""
    sag = jnp.mean(log.ref_pos[-n_hold:, 2] - log.quad_pos[-n_hold:, 2])
    return sag, jnp.clip(sag, -z_tol, z_tol)


def demanding(ref_acc, demand_frac: float, gravity=GRAVITY):
    """(n,) bool: the samples of the demanding phases, where the reference's thrust demand per kg above
    hover, |a|^2 + 2 g a_z (m^2/s^4; ``ref_acc`` (n, 3) m/s^2, world, z up), is at least ``demand_frac`` of
    its maximum (and positive)."""
    d = jnp.sum(ref_acc**2, axis=-1) + 2.0 * gravity * ref_acc[:, 2]
    return (d >= demand_frac * jnp.max(d)) & (d > 0)


def achievement(log, mask, dt_log: float, window: float):
    """Acceleration achieved in the demanding phases (``mask``, (n,) bool), traceable: for every sample i
    of a phase the vehicle's and the reference's mean acceleration over [t_i, t_i + window] along the
    reference's acceleration direction at t_i, (v(t_i + window) - v(t_i)) . a_ref(t_i)/|a_ref(t_i)| /
    window (m/s^2); per phase (a run of consecutive samples) the largest vehicle value over the largest
    reference value; returns the smallest ratio over the phases (1 where there is none).  A response that
    lags by less than the window still reaches its full acceleration; a thrust-limited one does not."""
    n = mask.shape[0]
    k = max(1, int(round(window / dt_log)))
    ahead = jnp.minimum(jnp.arange(n) + k, n - 1)
    amag = jnp.sqrt(jnp.sum(log.ref_acc**2, axis=-1))
    unit = log.ref_acc / jnp.where(amag > 0, amag, 1.0)[:, None]
    span = (k * dt_log)
    a_veh = jnp.sum((log.quad_vel[ahead] - log.quad_vel) * unit, axis=-1) / span
    a_ref = jnp.sum((log.ref_vel[ahead] - log.ref_vel) * unit, axis=-1) / span
    starts = mask & ~jnp.concatenate([jnp.zeros(1, bool), mask[:-1]])
    phase = jnp.where(mask, jnp.cumsum(starts) - 1, n)  # phase index; n: outside every phase
    best = jax.ops.segment_max(jnp.where(mask, a_veh, -jnp.inf), phase, num_segments=n + 1)
    want = jax.ops.segment_max(jnp.where(mask, a_ref, -jnp.inf), phase, num_segments=n + 1)
    valid = want > 0
    ratio = jnp.min(jnp.where(valid, best / jnp.where(valid, want, 1.0), jnp.inf))
    return jnp.where(jnp.any(valid), ratio, 1.0)


def pinned_share(log, mask, u1_max, thrust_tol: float):
    """Share of the demanding samples (``mask``) at which the collective thrust is at its limit:
    max(U1 commanded, U1 applied) >= (1 - ``thrust_tol``) ``u1_max`` (N; inf: never)."""
    u1 = jnp.maximum(log.controls[:, 0], log.controls_cmd[:, 0])
    pinned = (u1 >= (1.0 - thrust_tol) * u1_max) & mask
    return jnp.sum(pinned) / jnp.maximum(jnp.sum(mask), 1)


def _geometry(log, mission, library: bool):
    """(D m, destination (3,) m, time the reference arrives s) of the one edge or a library mission."""
    if library:
        edge = jnp.max(jnp.sqrt(jnp.sum((log.ref_pos - start_point(mission)) ** 2, axis=-1)))
        t_end_edge = motion_end(mission)
        return edge, mission_reference(mission, t_end_edge).pos, t_end_edge
    edge = mission.edge_length
    dest = mission.start + edge * mission.directions[-1]  # one edge: the destination
    return edge, dest, (2.0 * mission.accel_time + mission.cruise_time) + mission.settle_time


def run_summary(log, status, mission, dt_log: float, crit: Criterion, vertical: bool = False,
                library: bool = False, u1_max=jnp.inf, gravity=GRAVITY) -> dict:
    """Scalars of one run from its (coarse) log, traceable: ``e_max_xy_m`` (the raw tracking error),
    ``e_max_z_m``, ``vz_end_mps`` (mean vertical speed over the drift window), ``arrival_s``,
    ``first_reach_s``, ``pass_xy``, ``pass``, ``slack`` (the cable went slack: status bit 1 or 256),
    ``status``, and the new criterion's ``accel_ratio`` (:func:`achievement`), ``pinned_share``
    (:func:`pinned_share`), ``offset_z_m`` (the hold's steady offset z_ref - z, m) and ``e_net_m`` (the
    tracking error the criterion judges, m).  ``dt_log``: the log's sample interval, s.  ``u1_max``: the
    cell's thrust limit, N; ``gravity``, m/s^2.

    ``pass_xy`` (the path): no fatal status, tracking within tolerance, arrival in time, the commanded
    acceleration achieved; ``pass`` adds the thrust off its limit and the altitude held
    (:class:`Criterion`).

    ``vertical`` (a climb or descent, static): the tracking error and the arrival distance are measured in
    3-D (``e_max_xy_m`` holds the 3-D error), net of the hold's steady altitude offset (clipped to
    +-z_tol): an error between none and that offset counts as none.  ``e_max_z_m`` <= ``z_tol`` is not
    applied (a moving altitude reference would make it meaningless); the offset itself must be within it.

    ``library`` (static): ``mission`` is any mission of the library, its size D the largest distance of
    the logged reference from its start point, the destination its end point, the reference's arrival
    the end of its motion (:func:`~quadload_jax.missions.library.motion_end`)."""
    t = log.t
    err = log.ref_pos - log.quad_pos
    axes = 3 if vertical else 2
    edge, dest, t_end_edge = _geometry(log, mission, library)
    n_drift = max(1, int(round(crit.drift_window / dt_log)))
    sag, explained = explained_offset(log, n_drift, crit.z_tol)
    explained = explained if vertical else 0.0
    net = jnp.concatenate([err[:, :2], _beyond(err[:, 2:], explained)], axis=-1)
    e_net = jnp.max(jnp.sqrt(jnp.sum(net[:, :axes] ** 2, axis=-1)))
    to_dest = dest - log.quad_pos
    to_dest = jnp.concatenate([to_dest[:, :2], _beyond(to_dest[:, 2:], explained)], axis=-1)
    dist = jnp.sqrt(jnp.sum(to_dest[:, :axes] ** 2, axis=-1))
    outside = dist > jnp.maximum(crit.arrive_abs, crit.arrive_frac * edge)
    # first time after which it stays inside: one sample after the last outside sample
    last_out = jnp.max(jnp.where(outside, t, -jnp.inf))
    arrival = jnp.where(outside[-1], jnp.inf, jnp.where(jnp.any(outside), last_out + dt_log, t[0]))
    vz_mean = jnp.mean(log.quad_vel[-n_drift:, 2])
    e_max_z = jnp.max(jnp.abs(err[:, 2]))
    mask = demanding(log.ref_acc, crit.demand_frac, gravity)
    ratio = achievement(log, mask, dt_log, crit.accel_window)
    share = pinned_share(log, mask, u1_max, crit.thrust_tol)
    ok_xy = (((status & plant_mod.STATUS_FATAL) == 0) & (e_net <= jnp.maximum(crit.e_abs, crit.e_frac * edge))
             & (arrival <= t_end_edge + crit.arrive_window) & (ratio >= crit.accel_ratio_min))
    held = jnp.abs(sag) <= crit.z_tol if vertical else e_max_z <= crit.z_tol
    ok = ok_xy & (share <= crit.pinned_share_max) & (jnp.abs(vz_mean) <= crit.vz_tol) & held
    return {
        "e_max_xy_m": jnp.max(jnp.sqrt(jnp.sum(err[:, :axes] ** 2, axis=-1))),
        "e_max_z_m": e_max_z,
        "vz_end_mps": vz_mean,
        "arrival_s": arrival,
        "first_reach_s": jnp.min(jnp.where(outside, jnp.inf, t)),
        "pass_xy": ok_xy,
        "pass": ok,
        "slack": (status & (plant_mod.STATUS_SLACK | plant_mod.STATUS_CABLE_SLACKENED)) != 0,
        "status": status,
        "accel_ratio": ratio,
        "pinned_share": share,
        "offset_z_m": sag,
        "e_net_m": e_net,
    }
