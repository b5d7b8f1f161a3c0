"""The critical-mass criterion asks whether the vehicle can fly the motion with the load
(quadload_jax.critical_mass.criterion): the commanded acceleration achieved in the demanding phases, the
collective thrust off its limit there, tracking and arrival judged net of the controller's steady altitude
offset.  Synthetic logs for the rules (no closed loop), then the simulated climb surface of the paper
plant's PD against the vertical thrust bound (float32, 84 closed loops of 20 s: about 15 s).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax import critical_mass as cm
from quadload_jax.controllers.registry import get_controller
from quadload_jax.critical_mass.criterion import achievement, demanding
from quadload_jax.missions.library import mission_reference

F32 = jnp.float32
G = 9.81
DT_LOG = 0.05


class _Log(NamedTuple):  # what run_summary reads of a rollout's log
    t: jnp.ndarray
    quad_pos: jnp.ndarray
    quad_vel: jnp.ndarray
    ref_pos: jnp.ndarray
    ref_vel: jnp.ndarray
    ref_acc: jnp.ndarray
    controls: jnp.ndarray
    controls_cmd: jnp.ndarray


def _flown(mission, duration, lag=0.0, sag=0.0, thrust=10.0, pinned_from=np.inf, pinned_to=np.inf):
    """A log of ``mission``'s reference flown ``lag`` s late and ``sag`` m below it, the collective thrust
    ``thrust`` N (``1e3`` N from ``pinned_from`` to ``pinned_to`` s: at any limit)."""
    t = jnp.arange(0.0, duration + 1e-9, DT_LOG)
    ref = jax.vmap(lambda s: mission_reference(mission, s))(t)
    late = jax.vmap(lambda s: mission_reference(mission, s))(jnp.maximum(t - lag, 0.0))
    u1 = jnp.where((t >= pinned_from) & (t < pinned_to), 1e3, thrust)
    controls = jnp.stack([u1, 0 * t, 0 * t, 0 * t], axis=-1)
    return _Log(t, late.pos - jnp.array([0.0, 0.0, sag]), late.vel, ref.pos, ref.vel, ref.acc, controls, controls)


@functools.partial(jax.jit, static_argnames=("vertical",))
def _judge(log, mission, u1_max, vertical):
    return cm.run_summary(log, jnp.asarray(0), mission, DT_LOG, cm.Criterion(), vertical, False, u1_max, G)


def _climb(accel=1.0):
    return cm.scaled_mission(accel, hold_time=5.0, direction="up")


def test_demanding_phases_are_where_the_reference_needs_most_thrust():
    for direction, window in (("x", [(0.0, 2.5), (12.5, 15.0)]), ("up", [(0.0, 2.5)]), ("down", [(12.5, 15.0)])):
        m = cm.scaled_mission(2.0, hold_time=5.0, direction=direction)
        log = _flown(m, 20.0)
        mask = np.asarray(demanding(log.ref_acc, 0.5, G))
        t = np.asarray(log.t)
        inside = np.zeros_like(mask)
        for a, b in window:
            inside |= (t > a + 1e-6) & (t < b - 1e-6)
        assert np.all(mask[inside]) and not np.any(mask[~inside & ~np.isclose(t % 2.5, 0.0, atol=1e-6)]), direction


def test_a_steady_sag_beyond_the_arrival_radius_is_explained_not_a_failure():
    # a 31.25 m climb: arrival radius 0.625 m, tolerance 3.125 m; PD's m_L g/(m_q K_pz) is 0.8 m for 1.63 kg
    m = _climb()
    out = _judge(_flown(m, 20.0, sag=0.8), m, 20.0, True)
    assert bool(out["pass"]) and bool(out["pass_xy"])
    assert float(out["offset_z_m"]) == pytest.approx(0.8, rel=1e-5)
    assert float(out["e_max_xy_m"]) == pytest.approx(0.8, rel=1e-5)  # the raw 3-D error
    assert float(out["e_net_m"]) == pytest.approx(0.0, abs=1e-5)  # net of the offset
    assert float(out["arrival_s"]) <= 15.0
    # an offset beyond z_tol (1 m) explains only 1 m, and the altitude is not held
    out = _judge(_flown(m, 20.0, sag=1.2), m, 20.0, True)
    assert not bool(out["pass"]) and float(out["e_net_m"]) == pytest.approx(0.2, abs=1e-4)


def test_a_lag_is_no_failure_a_missing_acceleration_is():
    m = _climb()
    for lag in (0.0, 0.3, 0.8):
        log = _flown(m, 20.0, lag=lag)
        ratio = float(achievement(log, demanding(log.ref_acc, 0.5, G), DT_LOG, 1.0))
        assert ratio == pytest.approx(1.0, abs=0.02), lag
    # the vehicle reaches 0.8 a, and keeps accelerating at 0.8 a until it has the reference's speed
    log = _flown(m, 20.0)
    t = log.t
    v = jnp.minimum(0.8 * t, 2.5)  # a = 1 m/s^2: 2.5 m/s cruise
    vel = log.quad_vel.at[:, 2].set(jnp.where(t < 15.0, v, log.quad_vel[:, 2]))
    ratio = float(achievement(log._replace(quad_vel=vel), demanding(log.ref_acc, 0.5, G), DT_LOG, 1.0))
    assert ratio == pytest.approx(0.8, abs=0.01)
    out = _judge(log._replace(quad_vel=vel), m, 20.0, True)
    assert not bool(out["pass_xy"]) and not bool(out["pass"])


def test_thrust_pinned_in_the_demanding_phase_fails_the_default_criterion_only():
    m = _climb()
    # pinned through the accelerating phase (0-2.5 s): pinned_share 1; in the braking phase: not demanding
    out = _judge(_flown(m, 20.0, pinned_from=0.0, pinned_to=2.5), m, 20.0, True)
    assert float(out["pinned_share"]) == pytest.approx(1.0) and bool(out["pass_xy"]) and not bool(out["pass"])
    out = _judge(_flown(m, 20.0, pinned_from=12.5, pinned_to=15.0), m, 20.0, True)
    assert float(out["pinned_share"]) == 0.0 and bool(out["pass"])
    out = _judge(_flown(m, 20.0, pinned_from=0.0, pinned_to=2.5), m, jnp.inf, True)  # no limit: never pinned
    assert float(out["pinned_share"]) == 0.0 and bool(out["pass"])


def test_climb_surface_falls_with_acceleration_within_the_thrust_bound():
    """The paper plant's PD in a climb: the simulated critical mass does not rise with the acceleration and
    stays within the vertical thrust bound U1_max/(g + a) - m_q (+5 % + 0.01 kg: the bisection's grid)."""
    ctrl, gains = get_controller("pd", dtype=F32)
    # 2 probes: the probe call has the bisection calls' batch shape (12), one compilation for all 7 calls
    s = cm.simulated_surface(ctrl, gains, [13.0, 20.0], [0.5, 1.0, 2.0], name="pd", method="bisect", n_probe=2,
                             iters=6, hold_time=5.0, m_range=(0.02, 1.0), dtype=F32, unlimited=False,
                             direction="up")
    bound = np.asarray(cm.critical_vertical_mass(np.array([[13.0], [20.0]]), np.array([0.5, 1.0, 2.0]), 1.0, G))
    np.testing.assert_allclose(s.analytic, bound, rtol=1e-5)
    assert np.all(s.m_cm > 0)
    assert np.all(np.diff(s.m_cm, axis=1) <= 1e-9), s.m_cm  # no rise with the acceleration
    assert np.all(s.m_cm <= 1.05 * bound + 0.01), (s.m_cm, bound)
    assert np.all(s.m_cm >= 0.7 * bound), (s.m_cm, bound)  # thrust, not the rule, sets it
